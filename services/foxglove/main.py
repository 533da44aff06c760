"""`cellguard foxglove`: the cell's Zenoh keys into a Foxglove WebSocket server (foxglove-sdk), on one loop."""

from __future__ import annotations

import argparse
import threading
import time

from services.common.zenoh_io import add_zenoh_arguments, warn

BATCH = 2000  # samples handled per turn before the loop looks at new subscribers and the stop flag
WAIT_S = 0.05


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.launcher.main import DEFAULT_CELL

    p.add_argument("cell", nargs="?", default=str(DEFAULT_CELL), metavar="CELL",
                   help="cell file (default: cells/two_arm.yaml), or with --cell-from-network the cell's name")
    p.add_argument("--cell-from-network", action="store_true", help="fetch the cell from the cellguard/<cell>/cell queryable")
    p.add_argument("--host", default="127.0.0.1", help="address the WebSocket server listens on (default 127.0.0.1; 0.0.0.0: every interface)")
    p.add_argument("--port", type=_port, default=8765, help="WebSocket port (default 8765, Foxglove's; 0: any free port)")
    add_zenoh_arguments(p)


def _port(s: str) -> int:
    if not s.isdigit() or not 0 <= int(s) <= 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port 0..65535, got {s!r}")
    return int(s)


def run(args: argparse.Namespace) -> int:
    from services.common.cell import CellError
    from services.common.cellshare import service_cell

    try:
        cell, session = service_cell(args)
    except CellError as exc:
        warn(f"error: {exc}")
        return 2
    import foxglove

    from services.common.service import Service
    from services.foxglove.core import MESSAGE_ENCODING, SCHEMA_ENCODING, Bridge

    bridge = Bridge(cell)
    ctx = foxglove.Context()
    wanted = threading.Event()  # a client subscribed to the bodies: send their meshes (they are not sent every cycle)

    class Listener(foxglove.ServerListener):
        def on_subscribe(self, client, channel) -> None:
            if channel.topic == bridge.bodies_topic:
                wanted.set()

    try:
        server = foxglove.start_server(name=f"cellguard {cell.name}", host=args.host, port=args.port, context=ctx,
                                       server_listener=Listener())
    except Exception as exc:  # the port is taken, the address is not ours
        warn(f"error: cannot start the Foxglove WebSocket server on {args.host}:{args.port}: {exc}")
        if session is not None:
            session.close()
        return 1
    channels = {t.topic: foxglove.Channel(t.topic, schema=foxglove.Schema(name=t.schema_name, encoding=SCHEMA_ENCODING, data=t.schema),
                                          message_encoding=MESSAGE_ENCODING, context=ctx)
                for t in bridge.topics.values()}
    svc = Service("foxglove", args, session=session)
    count = {"sent": 0}

    def on_sample(s) -> None:
        for out in bridge.on_sample(str(s.key_expr), s.payload.to_bytes()):
            channels[out.topic].log(out.data, log_time=out.log_ns)
            count["sent"] += 1

    for expr in bridge.subscriptions():
        svc.subscribe(expr, on_sample)
    svc.alive(cell.name)

    def turn() -> None:
        if wanted.is_set():
            wanted.clear()
            out = bridge.scene(time.time_ns())
            channels[out.topic].log(out.data, log_time=out.log_ns)
        svc.take(WAIT_S, BATCH)

    def finish() -> None:
        server.stop()
        print(f"foxglove bridge stopped: {count['sent']} messages sent, {bridge.rejected} samples refused, "
              f"{bridge.bodies.skipped} cycles not posed", flush=True)

    svc.ready(f"foxglove bridge ready: ws://{args.host}:{server.port} for cell {cell.name} ({len(channels)} topics)")
    svc.run(turn, finish)
    return 0

"""`cellguard router`: a Zenoh router for the services of a cell to meet at (tests, single-host runs)."""

from __future__ import annotations

import signal
import threading

from services.common.zenoh_io import DEFAULT_ENDPOINT, add_zenoh_arguments, make_config


def add_arguments(p) -> None:
    add_zenoh_arguments(p)


def run(args) -> int:
    import zenoh

    listen = args.listen or [DEFAULT_ENDPOINT]
    conf = make_config(args.config, args.connect, listen, "router")
    try:
        session = zenoh.open(conf)
    except Exception as exc:
        print(f"error: cannot start router on {', '.join(listen)}: {exc}", flush=True)
        return 1
    print(f"router listening on {', '.join(listen)}", flush=True)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    stop.wait()
    session.close()
    return 0

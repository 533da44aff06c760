"""`cellguard monitor`: Zenoh samples and liveliness into the monitor core, redrawn a few times a second."""

from __future__ import annotations

import argparse
import shutil
import sys
import time

from services.common.zenoh_io import add_zenoh_arguments, warn

IDLE_S = 0.005
BATCH = 2000
CLEAR = "\x1b[H\x1b[J"  # cursor home, clear to the end of the screen
EOL = "\x1b[K"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("cell", metavar="CELL", nargs="?", help="cell file (YAML): gives the cell name and lists its robots up front")
    p.add_argument("--cell-name", metavar="NAME", help="cell name, without the file (e.g. against a replay on another host)")
    p.add_argument("--once", action="store_true", help="collect for --window seconds, print one snapshot and exit (1 when nothing arrived)")
    p.add_argument("--window", type=_seconds, default=1.5, metavar="S", help="collection time for --once (default 1.5)")
    p.add_argument("--interval", type=_seconds, metavar="S",
                   help="refresh period (default 0.25 on a terminal, 1 when the output is not a terminal)")
    add_zenoh_arguments(p)


def _seconds(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {s!r}") from None
    if not 0.05 <= v <= 3600:
        raise argparse.ArgumentTypeError(f"must be between 0.05 and 3600 s, got {s}")
    return v


def run(args: argparse.Namespace) -> int:
    from protocol import keys
    from protocol.errors import ProtocolError

    robots: tuple[str, ...] = ()
    if args.cell:
        from services.common.cell import CellError, load_cell

        try:
            cell = load_cell(args.cell)
        except CellError as exc:
            warn(f"error: {exc}")
            return 2
        if args.cell_name and args.cell_name != cell.name:
            warn(f"error: --cell-name {args.cell_name} differs from the cell file's name {cell.name}")
            return 2
        name, robots = cell.name, tuple(r.id for r in cell.robots)
    elif args.cell_name:
        try:
            name = keys.check_id("cell", args.cell_name)
        except ProtocolError as exc:
            warn(f"error: --cell-name: {exc}")
            return 2
    else:
        warn("error: give a CELL file or --cell-name NAME")
        return 2

    import zenoh

    from services.common.service import Service
    from services.monitor.core import MonitorState, render

    tty = sys.stdout.isatty() and not args.once
    interval = args.interval or (0.25 if tty else 1.0)
    state = MonitorState(name, robots)
    svc = Service("monitor", args)
    clock = svc.clock
    fifo = zenoh.handlers.FifoChannel
    sub = svc.hold(svc.session.declare_subscriber(keys.everything(name), fifo(65536)))
    live = svc.hold(svc.session.liveliness().declare_subscriber(keys.all_alive(name), fifo(1024), history=True))
    put = zenoh.SampleKind.PUT

    def drain() -> int:
        n = 0
        while n < BATCH:
            s = sub.try_recv()
            if s is None:
                break
            if s.kind == put:
                state.on_sample(str(s.key_expr), s.payload.to_bytes(), clock())
            n += 1
        while True:
            s = live.try_recv()
            if s is None:
                break
            state.on_alive(str(s.key_expr), s.kind == put, clock())
        return n

    def snapshot() -> list[str]:
        now = clock()
        stamp = time.strftime("%H:%M:%S", time.localtime(now / 1e9)) + f".{now // 1_000_000 % 1000:03d}"
        return render(state.view(now), stamp)

    try:
        if args.once:
            end = time.monotonic() + args.window
            while not svc.stop.is_set() and time.monotonic() < end:
                if drain() == 0:
                    time.sleep(IDLE_S)
            drain()
            print("\n".join(snapshot()), flush=True)
            v = state.view(clock())
            return 0 if (v.received or v.alive) else 1
        next_draw = 0.0
        while not svc.stop.is_set():
            n = drain()
            if time.monotonic() >= next_draw:
                lines = snapshot()
                if tty:
                    width = shutil.get_terminal_size().columns
                    sys.stdout.write(CLEAR + (EOL + "\n").join(line[:width] for line in lines) + EOL + "\n")
                else:
                    sys.stdout.write("\n".join(lines) + "\n\n")
                sys.stdout.flush()
                next_draw = time.monotonic() + interval
            if n == 0:
                time.sleep(IDLE_S)
    except BrokenPipeError:  # `cellguard monitor | head`
        pass
    finally:
        svc.close()
    return 0

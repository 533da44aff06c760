"""A watcher for tests that run on other hosts (network namespaces): one JSON line per joints, Closest, Override and
ControllerCommand of a cell, and per liveliness change, stamped with this host's monotonic clock at arrival.

    python tests/netwatch.py ENDPOINT CELL [--mode peer|client]

Started with `ip netns exec NS`, it sees the cell from that host; the monotonic clock is the machine's, so the test
compares its stamps with its own (e.g. the moment it cut a link).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import zenoh  # noqa: E402

from protocol import keys  # noqa: E402
from protocol.errors import ProtocolError  # noqa: E402
from protocol.messages import CellJoints, Closest, ControllerCommand, Override, decode  # noqa: E402
from services.common.zenoh_io import make_config  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("endpoint")
    ap.add_argument("cell")
    ap.add_argument("--mode", default="peer", choices=("peer", "client"))
    args = ap.parse_args()
    lock = threading.Lock()

    def emit(d: dict) -> None:
        d["t"] = time.monotonic()
        line = json.dumps(d)
        with lock:
            sys.stdout.write(line + "\n")
            sys.stdout.flush()

    def on(cls, fields):
        def cb(s):
            try:
                m = decode(s.payload.to_bytes(), cls)
            except ProtocolError:
                return
            emit({"kind": cls.__name__, **{f: getattr(m, f) for f in fields}})
        return cb

    def on_joints(s):
        # one CellJoints a cycle: a "JointState" line per robot in it, as the readers of these lines take them
        try:
            m = decode(s.payload.to_bytes(), CellJoints)
        except ProtocolError:
            return
        for js in m.robots:
            emit({"kind": "JointState", "robot": js.robot, "cycle": js.cycle})

    z = zenoh.open(make_config(None, [args.endpoint], [], args.mode))
    c = args.cell
    subs = [
        z.declare_subscriber(keys.joints(c), on_joints),
        z.declare_subscriber(keys.all_closest(c), on(Closest, ("robot", "cycle", "complete", "missing", "distance", "link_speed"))),
        z.declare_subscriber(keys.all_overrides(c), on(Override, ("robot", "cycle", "value", "hold", "reason", "d_max", "policy"))),
        z.declare_subscriber(keys.all_commands(c), on(ControllerCommand, ("robot", "cycle", "override_cycle", "value", "hold", "reason",
                                                                          "latency_ns"))),
        z.liveliness().declare_subscriber(keys.all_alive(c), lambda s: emit({"kind": "alive", "key": str(s.key_expr),
                                                                               "up": s.kind == zenoh.SampleKind.PUT}), history=True),
    ]
    emit({"kind": "ready"})
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        for s in subs:
            s.undeclare()
    return 0


if __name__ == "__main__":
    import os
    import signal

    signal.signal(signal.SIGTERM, lambda *_: os._exit(0))
    sys.exit(main())

"""The `cellguard` command: one verb per service or tool, each in its own module, imported on use."""

from __future__ import annotations

import argparse
import importlib
import sys

# verb -> (module with add_arguments(parser) and run(args) -> int, one-line help)
VERBS = {
    "run": ("services.launcher.main", "run every service of a cell on this host and summarise the run"),
    "check": ("services.tools.check", "validate a cell file (--json: print the resolved cell)"),
    "distance": ("services.tools.distance", "exact minimum distances of every robot at given joints"),
    "view": ("services.tools.view", "PNG of the cell at given joints: links, tools, obstacles and each robot's closest segment"),
    "sim": ("services.controller_sim.main", "robot controller simulator serving the ASCII protocol over TCP"),
    "gateway": ("services.gateway.main", "controller gateway: joints onto Zenoh, overrides to the controller"),
    "worker": ("services.worker.main", "distance worker: exact minimum distances of one robot (or shard) per cycle"),
    "aggregator": ("services.aggregator.main", "collects a robot's shards per cycle, picks the closest link, adds witness velocities"),
    "decider": ("services.decider.main", "turns each robot's closest distance into a speed override (or HOLD)"),
    "resume": ("services.tools.resume", "release a latched HOLD of a robot"),
    "record": ("services.recorder.main", "record every message of a cell to MCAP"),
    "replay": ("services.replay.main", "republish a recorded MCAP trace on Zenoh (or --check it offline)"),
    "monitor": ("services.monitor.main", "live terminal view of a cell, fed only by Zenoh"),
    "foxglove": ("services.foxglove.main", "the cell live in Foxglove: a WebSocket server (ws://localhost:8765) fed by Zenoh"),
    "ros2": ("services.ros2.main", "the cell as ROS 2 topics (rmw_zenoh): joint states, closest markers, overrides, states; resume"),
    "plot": ("services.tools.plot", "PNG figures of distance, d_max and override over time from a trace"),
    "router": ("services.router", "a Zenoh router for the services to meet at"),
    "bench": ("services.tools.bench", "the figures side by side: engine vs exhaustive, joints -> Closest, the loop at 100-500 Hz, recorder, scaling"),
}


# verbs that run until a stop signal (services.common.zenoh_io.stop_flag): the services, and the launcher
STOPPED_BY_SIGNAL = {"sim", "gateway", "worker", "aggregator", "decider", "record", "replay", "monitor", "foxglove", "ros2", "router",
                     "run"}

# verbs that do a share of every cycle's work: they may be pinned to CPUs (--cpus) and ask for fast CPU wake-ups (--cpu-latency-us)
PINNABLE = {"worker", "aggregator", "decider", "gateway", "sim"}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole parser, or with ``only`` just that verb's options (importing one module, not all)."""
    p = argparse.ArgumentParser(prog="cellguard", description="Exact mesh-distance collision avoidance for robot cells.")
    sub = p.add_subparsers(dest="verb", metavar="VERB")
    sub.required = True
    for verb, (module, help_text) in VERBS.items():
        sp = sub.add_parser(verb, help=help_text, description=help_text)
        sp.set_defaults(_module=module)
        if only is None or verb == only:
            importlib.import_module(module).add_arguments(sp)
            if verb in PINNABLE:
                from services.common.cliargs import add_cpu_latency_argument, add_cpus_argument

                add_cpus_argument(sp)
                add_cpu_latency_argument(sp)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    only = argv[0] if argv and argv[0] in VERBS else ""
    args = build_parser(only).parse_args(argv)
    mod = importlib.import_module(args._module)
    if args.verb in PINNABLE:
        from services.common.cliargs import apply_cpus, hold_cpu_latency

        why = apply_cpus(args.cpus) or hold_cpu_latency(args.cpu_latency_us)
        if why:
            print(f"error: {why}", file=sys.stderr)
            return 2
    try:
        return int(mod.run(args) or 0)
    except KeyboardInterrupt:
        return 130


def entry() -> None:
    """The program: ``main``, then out without Python's own shutdown.

    A service has closed everything of its own (files, sockets, its Zenoh session) when ``main``
    returns; what is left is Python joining threads the Zenoh binding started for callbacks, which
    can wait for good on a channel Zenoh has not dropped yet. Leaving with os._exit after flushing
    the output cannot hang there.
    """
    import faulthandler
    import os
    import signal

    if len(sys.argv) > 1 and sys.argv[1] in STOPPED_BY_SIGNAL:  # before any thread starts (see block_stop_signals)
        from services.common.zenoh_io import block_stop_signals

        block_stop_signals()
    # SIGUSR1 prints every thread's Python stack on stderr, from a C handler that needs no GIL: a process that does
    # not stop (a Zenoh call blocked while holding the GIL) says where it is before it is killed.
    try:
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    except (OSError, ValueError, AttributeError):  # a stderr with no file descriptor: no stacks on request, nothing else lost
        pass
    try:
        rc = main()
    except SystemExit as exc:
        rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if not isinstance(exc.code, int) and exc.code is not None:
            print(exc.code, file=sys.stderr)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(rc)


if __name__ == "__main__":
    entry()

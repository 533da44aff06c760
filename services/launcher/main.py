"""`cellguard run [CELL]`: start every service of a cell on this host, show progress, stop cleanly, summarise."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from protocol.keys import shard_name
from protocol.messages import LAWS, POLICIES, POLICY_OFF
from services.common.zenoh_io import DEFAULT_ENDPOINT

DEFAULT_CELL = Path(__file__).resolve().parent.parent.parent / "cells" / "two_arm.yaml"
READY_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 10.0


def add_arguments(p) -> None:
    p.add_argument("cell", nargs="?", default=str(DEFAULT_CELL), metavar="CELL", help="cell file (default: cells/two_arm.yaml)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: when every program has finished)")
    p.add_argument("--no-avoidance", action="store_true", help="run the programs at full speed: distances are measured, never acted on")
    p.add_argument("--policy", choices=POLICIES, help="override policy (default: the cell's)")
    p.add_argument("--law", choices=LAWS, help="override law (default: the cell's)")
    p.add_argument("--record", metavar="FILE.mcap", help="record every message to MCAP")
    p.add_argument("--listen", default=DEFAULT_ENDPOINT, metavar="ENDPOINT",
                   help=f"Zenoh endpoint the run listens on, for any subscriber to watch (default {DEFAULT_ENDPOINT})")
    p.add_argument("--logs", metavar="DIR", help="keep every process's output in DIR (default: a temporary folder, removed)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--no-truth", action="store_true",
                   help="skip the true minimum distance over every simulator tick at the end (the summary's "
                        "min_true_distance and min_self_distance are null): a long run's summary at once, its trace "
                        "(--record) still holds every tick to judge later")
    p.add_argument("--pin-workers", action="store_true",
                   help="pin each distance worker to its own CPU (round robin over the CPUs this process may use)")
    p.add_argument("--timeout", type=float, default=120.0, metavar="S", help="give up if the programs have not finished after S seconds")
    from services.common.cliargs import add_cpu_latency_argument

    add_cpu_latency_argument(p)  # held by this process for the whole run: the kernel applies it to every CPU


def worker_cpus(n: int, available) -> list[int]:
    """One CPU for each of ``n`` workers, round robin over ``available``: two workers never share a CPU while there are enough."""
    cpus = sorted(available)
    return [cpus[i % len(cpus)] for i in range(n)]


class Child:
    def __init__(self, name: str, args: list[str], logdir: Path, ready: str):
        self.name, self.args, self.ready_text = name, args, ready
        self.log_path = logdir / f"{name}.log"
        self._log = open(self.log_path, "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.p = subprocess.Popen([sys.executable, "-m", "services.cli", *args], stdout=self._log, stderr=subprocess.STDOUT, env=env,
                                  start_new_session=True)

    def output(self) -> str:
        self._log.flush()
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def is_ready(self) -> bool:
        return self.ready_text in self.output()

    def failed(self) -> int | None:
        return self.p.poll()

    def stop(self) -> None:
        if self.p.poll() is None:
            try:
                os.killpg(self.p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass

    def cpu_s(self) -> float | None:
        """CPU seconds (user + system) the process has used so far; None when it is gone or /proc has no answer."""
        return proc_cpu_s(self.p.pid)

    def reap(self, deadline: float) -> None:
        try:
            self.p.wait(max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            stacks_then_kill(self.p, self.name, self.log_path)
        self._log.close()


def stacks_then_kill(p: subprocess.Popen, name: str, log: Path) -> None:
    """A child that did not stop when asked: its Python stacks into its log (SIGUSR1, see services.cli), a line on
    stderr naming it and the log, then SIGKILL."""
    try:
        os.kill(p.pid, signal.SIGUSR1)
        time.sleep(0.5)
    except ProcessLookupError:
        pass
    print(f"{name} did not stop when asked; killed (its stacks at that moment are at the end of {log})", file=sys.stderr, flush=True)
    try:
        os.killpg(p.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    p.wait(5)


class RunFailed(RuntimeError):
    pass


def proc_cpu_s(pid: int) -> float | None:
    """CPU seconds of a live process from /proc/<pid>/stat (utime + stime), None when unreadable."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def cpu_shares(before: dict, after: dict, seconds: float) -> dict[str, float]:
    """Per process, its CPU between two readings as a percentage of one core over ``seconds``."""
    if seconds <= 0:
        return {}
    return {name: 100.0 * (after[name] - b) / seconds for name, b in before.items()
            if b is not None and after.get(name) is not None}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(args) -> int:
    from services.common.cell import CellError, load_cell

    try:
        cell = load_cell(args.cell)
    except CellError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.duration is not None and not args.duration > 0:
        print("error: --duration must be > 0", file=sys.stderr)
        return 2
    from services.common.cliargs import hold_cpu_latency

    why = hold_cpu_latency(args.cpu_latency_us)
    if why:
        print(f"error: {why}", file=sys.stderr)
        return 2
    logdir = Path(args.logs) if args.logs else Path(tempfile.mkdtemp(prefix="cellguard-run-"))
    logdir.mkdir(parents=True, exist_ok=True)
    out = sys.stderr if args.json else sys.stdout
    try:
        summary = _run(cell, args, logdir, out)
    except RunFailed as exc:
        print(f"error: {exc}", file=sys.stderr)
        print(f"logs of every process: {logdir}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary))
    else:
        _print_summary(summary, out)
    if not args.logs:
        for f in logdir.iterdir():
            f.unlink()
        logdir.rmdir()
    return 0


def _run(cell, args, logdir: Path, out) -> dict:
    import zenoh

    from protocol import keys
    from protocol.errors import ProtocolError
    from protocol.messages import CellJoints, Override, SimTruth, decode
    from services.common.cellshare import serve
    from services.common.zenoh_io import Inbox, make_config, stop_flag
    from services.launcher.core import RunLog
    from services.launcher.truth import true_min_in_parallel

    policy = args.policy or cell.policy.kind
    avoidance = not args.no_avoidance
    try:
        session = zenoh.open(make_config(None, [], [args.listen], "router"))
    except Exception as exc:
        raise RunFailed(f"cannot listen on {args.listen}: {exc} (is another run using it? pick one with --listen)") from None
    children: list[Child] = []
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}  # put back after (a run inside a test process)
    stop_requested = stop_flag()
    log = RunLog(cell)
    queryable = serve(session, cell)
    inbox = Inbox(session)
    # Only what the summary and the status line need: every sample taken costs this process CPU beside the loop's.
    J, O, T = range(3)
    inbox.subscribe(keys.joints(cell.name), J, stamp=True)
    # the arrival time of an Override here stands for its arrival at the gateway (same host, same clock)
    inbox.subscribe(keys.all_overrides(cell.name), O, stamp=True)
    inbox.subscribe(keys.sim_truth(cell.name), T, stamp=True)
    types = {J: (CellJoints, log.on_cell_joints), O: (Override, log.on_override), T: (SimTruth, log.on_truth)}
    z = ["--connect", args.listen]
    cellfile = str(Path(cell.path))

    def start(name, argv, ready):
        ch = Child(name, argv, logdir, ready)
        children.append(ch)
        return ch

    def wait_ready(group):
        end = time.monotonic() + READY_TIMEOUT_S
        while True:
            pending = [c for c in group if not c.is_ready()]
            if not pending:
                return
            for c in pending:
                if c.failed() is not None:
                    raise RunFailed(f"{c.name} exited with status {c.p.returncode} before it was ready: {_tail(c.output())}")
            if time.monotonic() > end or stop_requested.is_set():
                raise RunFailed(f"{', '.join(c.name for c in pending)} not ready within {READY_TIMEOUT_S:g} s")
            time.sleep(0.05)

    try:
        group = []
        if args.record:
            group.append(start("recorder", ["record", cellfile, "-o", args.record, "--force", *z], "recorder ready"))
        shards = [(r.id, k, cell.shards(r.id).count) for r in cell.robots for k in range(cell.shards(r.id).count)]
        cpus = worker_cpus(len(shards), os.sched_getaffinity(0)) if args.pin_workers else [None] * len(shards)
        for (rid, k, n), cpu in zip(shards, cpus):
            pin = [] if cpu is None else ["--cpus", str(cpu)]
            group.append(start(f"worker-{rid}-{shard_name(k, n)}", ["worker", cellfile, "--robot", rid, "--shard", f"{k}/{n}", *pin, *z], "ready"))
        # The aggregator's step runs in the decider's process: one hop and one process fewer a cycle.
        dec = ["decider", cellfile, "--aggregate", "--policy", policy if avoidance else POLICY_OFF, *z]
        if args.law:
            dec += ["--law", args.law]
        group.append(start("decider", dec, "decider ready"))
        wait_ready(group)
        port = free_port()
        sim = start("sim", ["sim", cellfile, "--port", str(port), "--truth", "--start", "hold", *z], "sim listening")
        wait_ready([sim])
        gw = start("gateway", ["gateway", cellfile, "--controller", f"127.0.0.1:{port}", *z], "gateway connected")
        wait_ready([gw])
        t0 = time.monotonic()
        # CPU of every process over the run (start-up, mostly loading meshes, left out)
        cpu0 = {**{c.name: c.cpu_s() for c in children}, "run": time.process_time()}
        last_line = 0.0
        interactive = out.isatty()
        while True:
            item = inbox.get(0.05)
            while item is not None:
                tag, sample, arrival = item
                cls, fold = types[tag]
                try:
                    msg = decode(sample.payload.to_bytes(), cls)
                except ProtocolError:
                    msg = None
                if msg is not None:
                    if tag == O:
                        fold(msg, arrival)
                    else:
                        fold(msg)
                item = inbox.get_nowait()
            now = time.monotonic()
            for c in children:
                if c.failed() is not None:
                    raise RunFailed(f"{c.name} exited with status {c.p.returncode}: {_tail(c.output())}")
            if now - last_line >= 0.5:
                last_line = now
                line = f"[{now - t0:6.2f} s] {log.status_line()}"
                print(("\r" + line) if interactive else line, end="" if interactive else "\n", file=out, flush=True)
            if stop_requested.is_set():
                print("\nstopping (interrupted)", file=out, flush=True)
                break
            if log.finished():
                break
            if args.duration is not None and now - t0 >= args.duration:
                break
            if now - t0 > args.timeout:
                raise RunFailed(f"programs not finished after {args.timeout:g} s (see --timeout); last: {log.status_line()}")
        if interactive:
            print(file=out)
        cpu1 = {**{c.name: c.cpu_s() for c in children}, "run": time.process_time()}
        log.cpu_percent = cpu_shares(cpu0, cpu1, time.monotonic() - t0)
    finally:
        deadline = time.monotonic() + STOP_TIMEOUT_S
        # The controller side first, so nothing moves without its guard (and no cycle starts that the workers,
        # stopping, would leave incomplete), then the loop, then the recorder, so the trace holds the whole run
        # (the simulator's last ticks of truth go out as it exits).
        stages = (("gateway", "sim"), None, ("recorder",))
        named = {n for s in stages if s for n in s}
        for stage in stages:
            group = [c for c in children if (c.name in stage if stage else c.name not in named)]
            if stage == ("recorder",):
                deadline = time.monotonic() + STOP_TIMEOUT_S  # its own time: a file killed unfinished has no summary
            for c in reversed(group):
                c.stop()
            for c in reversed(group):
                c.reap(deadline)
        inbox.close()
        queryable.undeclare()
        session.close()
        for s, h in old.items():
            signal.signal(s, h)
    if args.no_truth:
        true_min, computed, self_min = {}, 0, {}
    else:
        print(f"computing the true minimum distance over {len(log.truth)} simulator ticks ...", file=out, flush=True)
        true_min, computed, self_min = true_min_in_parallel(cell, log.truth)
    if log.truth_gaps():
        raise RunFailed(f"{log.truth_gaps()} simulator ticks never arrived: the true minimum would not cover them")
    s = log.summary(policy, avoidance, true_min, self_min, computed)
    s["truth"]["judged"] = not args.no_truth
    return s


def _tail(text: str, n: int = 6) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return " | ".join(lines[-n:]) if lines else "(no output)"


def _print_summary(s: dict, out) -> None:
    print(f"cell {s['cell']}, policy {s['policy']}, avoidance {'on' if s['avoidance'] else 'off'}, {s['cycles']} cycles", file=out)
    tr = s["truth"]
    if tr["judged"]:
        print(f"judged {tr['ticks']} simulator ticks (none missing), {tr['computed']} computed exactly", file=out)
    else:
        print(f"{tr['ticks']} simulator ticks (none missing), not judged (--no-truth)", file=out)
    lat = s["latency_ms"]
    if lat["p50"] is not None:
        print(f"loop latency (joints received -> override sent): p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms", file=out)
    if s.get("cpu_percent"):
        cpus = sorted(s["cpu_percent"].items(), key=lambda kv: -kv[1])
        print(f"CPU over the run, % of one core ({os.cpu_count()} here): " + ", ".join(f"{n} {v:.0f}" for n, v in cpus)
              + f"; all {sum(v for _, v in cpus):.0f}", file=out)
    for rid, r in s["robots"].items():
        d = "n/a" if r["min_true_distance"] is None else f"{r['min_true_distance']:.4f} m"
        if r["min_self_distance"] is not None:
            d += f" (own links {r['min_self_distance']:.4f} m)"
        t = (f"not finished ({r['waiting']})" if r["waiting"] else "not finished") if not r["finished"] else \
            f"finished in {r['program_time_s']:.2f} s (alone at full speed {r['nominal_time_s']:.2f} s)"
        t += f", held {r['held_s']:.2f} s, slowed {r['slowed_s']:.2f} s"
        if r["holds_why"]:
            t += ", held for: " + ", ".join(r["holds_why"])
        holds = f"holds {r['holds']}" + (f" ({r['nuisance_holds']} for late data with nothing near)" if r.get("nuisance_holds") else "")
        print(f"  {rid}: true min distance {d}, min override {100 * r['min_override']:.1f} %, {holds}, {t}", file=out)

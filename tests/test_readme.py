"""Every command the README shows runs and prints what it should, and CI runs exactly the README's test command."""

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

from conftest import ROOT, TWO_ARM, cell_of, cellguard, wait_for

README = (ROOT / "README.md").read_text()
BLOCKS = [[ln.strip() for ln in b.strip().splitlines() if ln.strip() and not ln.strip().startswith("#")]
          for b in re.findall(r"```sh\n(.*?)```", README, re.S)]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def cellguard_args(cmd: str) -> list[str]:
    """The arguments of the cellguard invocation of a README line (after any set-up steps)."""
    argv = shlex.split(cmd.split("&&")[-1].strip())
    assert argv[0].endswith("cellguard"), cmd
    return argv[1:]


def test_readme_starts_with_the_two_setup_commands():
    first, second = BLOCKS[0][0], BLOCKS[1][0]
    assert first.startswith("python3 -m venv .venv && ") and "cellguard run" in first
    assert second.startswith("python3 -m venv .venv && ") and "pytest" in second


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    assert BLOCKS[1][0] in ci.splitlines()


def test_console_script_is_installed():
    exe = Path(sys.executable).parent / "cellguard"
    assert exe.exists(), "pip install -e . must provide the cellguard console script"
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "run" in out.stdout and "distance" in out.stdout


def one_shot(args, timeout=600):
    out = cellguard(*args, timeout=timeout)
    assert out.returncode == 0, (args, out.stderr[-2000:])
    assert out.stdout.strip(), args
    return out.stdout


def option(args, name):
    return args[args.index(name) + 1] if name in args else None


def robot_lines(out: str) -> dict[str, str]:
    """The summary line of each robot in `cellguard run`'s text output: robot -> the rest of its line."""
    return dict(re.findall(r"^  (\w+): (true min distance .*)$", out, re.M))


def test_the_main_job_runs():
    out = one_shot(cellguard_args(BLOCKS[0][0]))
    assert re.search(r"^judged \d+ simulator ticks \(none missing\)", out, re.M), out
    lines = robot_lines(out)
    assert set(lines) == {r.id for r in cell_of(TWO_ARM).robots}, out  # the default cell
    for rid, line in lines.items():
        # each robot finished its program ("not finished" also holds "finished") and never touched anything
        m = re.match(r"true min distance (\d+\.\d+) m.*, (finished in \d+\.\d+ s|not finished)", line)
        assert m and m.group(2) != "not finished" and float(m.group(1)) > 0.0, (rid, line)


def check_run(args, out):
    s = json.loads(out.strip().splitlines()[-1])
    cell = cell_of(str(ROOT / args[1]))
    avoidance = "--no-avoidance" not in args
    assert s["cell"] == cell.name and s["avoidance"] == avoidance, s
    assert option(args, "--policy") in (None, s["policy"]), s
    assert set(s["robots"]) == {r.id for r in cell.robots} and all(r["finished"] for r in s["robots"].values()), s
    if avoidance:
        assert all(r["min_true_distance"] > 0.0 for r in s["robots"].values()), s
    if option(args, "--record"):
        assert Path(option(args, "--record")).stat().st_size > 0


def check_plot(args, out):
    files = out.split()
    assert sorted(Path(f).parent for f in files) == [Path(option(args, "-o"))] * len(files) and files, out
    assert all(Path(f).read_bytes()[:8] == PNG_MAGIC for f in files), out


def check_replay(args, out):
    assert "recomputed and equal" in out, out


def check_check(args, out):
    d = json.loads(out)
    cell = cell_of(str(ROOT / args[1]))
    assert d["cell"] == cell.name and [r["id"] for r in d["robots"]] == [r.id for r in cell.robots], out[:500]


def check_distance(args, out):
    """One line per robot (its minimum, the link and the object at it), one for its own links."""
    cell = cell_of(str(ROOT / args[1]))
    owners = {r.id for r in cell.robots} | {"obstacle"}
    for r in cell.robots:
        m = re.search(rf"^{r.id}: (\d+\.\d{{6}}) m  \w+ -> (\w+):(\w+)$", out, re.M)
        assert m and m.group(2) in owners, out
        assert m.group(2) != "obstacle" or m.group(3) in {o.id for o in cell.obstacles}, out
        assert re.search(rf"^{r.id} own links: (\d+\.\d{{6}} m  \w+ -> {r.id}:\w+|every pair beyond .* m)$", out, re.M), out


def check_view(args, out):
    assert out.strip() == option(args, "-o") and Path(out.strip()).read_bytes()[:8] == PNG_MAGIC, out


CHECKS = {"run": check_run, "plot": check_plot, "replay": check_replay, "check": check_check, "distance": check_distance,
          "view": check_view}


def test_the_example_commands_run_in_order():
    """The examples block: each prints what it should (the trace the run records is the one plotted and checked)."""
    assert {cellguard_args(cmd)[0] for cmd in BLOCKS[2]} <= set(CHECKS)
    for cmd in BLOCKS[2]:
        args = cellguard_args(cmd)
        CHECKS[args[0]](args, one_shot(args))


def test_the_by_hand_block_runs_as_a_system(spawn):
    """The services of the by-hand block, started in order, each ready; the monitor at the end sees them all."""
    procs = []
    for cmd in BLOCKS[3]:
        args = cellguard_args(cmd)
        if args[0] == "monitor":
            def sees_all():
                out = cellguard(*args, timeout=120).stdout
                return all(w in out for w in ("ur5", "ur10", "gateway", "worker")) and out

            wait_for(sees_all, "the monitor to see both robots, the gateway and the workers", every=0.5)
            continue
        procs.append(spawn(args, ready=True))
    for pr in reversed(procs):
        assert pr.stop() == 0, (pr.args, pr.output()[-2000:])

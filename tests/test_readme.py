"""Every command the README shows runs, and CI runs exactly the README's test command."""

import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

from conftest import ROOT

README = (ROOT / "README.md").read_text()
BLOCKS = [[ln.strip() for ln in b.strip().splitlines() if ln.strip() and not ln.strip().startswith("#")]
          for b in re.findall(r"```sh\n(.*?)```", README, re.S)]
READY = {"router": "router listening", "worker": "ready", "aggregator": "aggregator ready", "decider": "decider ready",
         "record": "recorder ready", "sim": "sim listening", "gateway": "gateway connected",
         "foxglove": "foxglove bridge ready", "ros2": "ros2 bridge ready"}
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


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


def one_shot(args, timeout=300):
    out = subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=ENV)
    assert out.returncode == 0, (args, out.stderr[-2000:])
    assert out.stdout.strip(), args
    return out.stdout


def test_the_main_job_runs():
    out = one_shot(cellguard_args(BLOCKS[0][0]))
    assert "true min distance" in out and "finished" in out


def test_the_example_commands_run_in_order():
    """The examples block: each runs to completion (the trace the run records is the one plotted and checked)."""
    for cmd in BLOCKS[2]:
        args = cellguard_args(cmd)
        out = one_shot(args)
        if args[0] == "replay":
            assert "recomputed and equal" in out
        if args[0] == "plot":
            assert all(Path(p).is_file() for p in out.split())
        if args[0] == "view":
            assert Path(out.strip()).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_by_hand_block_runs_as_a_system(tmp_path):
    """The services of the by-hand block, started in order, each ready; the monitor at the end sees them all."""
    procs = []
    try:
        for cmd in BLOCKS[3]:
            args = cellguard_args(cmd)
            if args[0] == "monitor":
                time.sleep(2.0)
                out = one_shot(args, timeout=60)
                assert "ur5" in out and "ur10" in out and "gateway" in out and "worker" in out, out
                continue
            log = open(tmp_path / f"{len(procs)}-{args[0]}.log", "w+")
            p = subprocess.Popen([sys.executable, "-m", "services.cli", *args], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=ENV,
                                 start_new_session=True)
            procs.append((p, log, args))
            end = time.monotonic() + 60
            while True:
                log.flush()
                text = Path(log.name).read_text()
                if READY[args[0]] in text:
                    break
                assert p.poll() is None and time.monotonic() < end, (args, text)
                time.sleep(0.1)
    finally:
        for p, log, args in reversed(procs):
            os.killpg(p.pid, signal.SIGTERM)
        for p, log, args in reversed(procs):
            assert p.wait(20) == 0, (args, Path(log.name).read_text()[-2000:])

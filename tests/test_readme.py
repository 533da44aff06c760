"""Every command the README shows runs, and CI runs exactly the README's test command."""

import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import ROOT

README = (ROOT / "README.md").read_text()
BLOCKS = re.findall(r"```sh\n(.*?)```", README, re.S)
SERVICES = {"sim": "sim listening", "gateway": "gateway", "router": "router listening"}


def commands():
    out = []
    for block in BLOCKS:
        for line in block.strip().splitlines():
            line = line.strip()
            if line and not line.startswith("#"):
                out.append(line)
    return out


def test_readme_starts_with_the_two_setup_commands():
    first, second = commands()[:2]
    assert first.startswith("python3 -m venv .venv && ") and "cellguard " in first
    assert second.startswith("python3 -m venv .venv && ") and "pytest" in second


def test_ci_runs_the_readme_test_command():
    second = commands()[1]
    ci = (ROOT / ".ci" / "run").read_text()
    assert second in ci.splitlines()


def test_console_script_is_installed():
    exe = Path(sys.executable).parent / "cellguard"
    assert exe.exists(), "pip install -e . must provide the cellguard console script"
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "check" in out.stdout and "distance" in out.stdout


def cellguard_part(cmd: str) -> list[str]:
    """The cellguard invocation of a README line (after any set-up steps)."""
    part = cmd.split("&&")[-1].strip()
    argv = shlex.split(part)
    exe = argv[0]
    assert exe.endswith("cellguard"), cmd
    return argv[1:]


@pytest.mark.parametrize("cmd", [c for c in commands()[2:] if "cellguard" in c] + [commands()[0]])
def test_readme_command_runs(cmd, tmp_path):
    args = cellguard_part(cmd)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    base = [sys.executable, "-m", "services.cli"]
    if args[0] in SERVICES:
        p = subprocess.Popen(base + args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True)
        try:
            line = p.stdout.readline()
            assert SERVICES[args[0]] in line, line
            time.sleep(1.0)
            assert p.poll() is None
        finally:
            os.killpg(p.pid, signal.SIGTERM)
            assert p.wait(15) == 0
    else:
        out = subprocess.run(base + args, cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
        assert out.returncode == 0, out.stderr
        assert out.stdout.strip()

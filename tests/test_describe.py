"""The README's key and message tables are what protocol.describe generates, and its plain-Zenoh watch line sees a live cell."""

from __future__ import annotations

import json
import os
import re
import select
import signal
import subprocess
import sys
import time

from conftest import ROOT, TWO_ARM, free_port
from protocol import describe, keys
from protocol.messages import MESSAGE_TYPES, CellJoints, JointState, decode, json_schema

README = (ROOT / "README.md").read_text()
ENV = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")


def watch_block() -> list[str]:
    """The README's sh block of the plain-Zenoh section: the lines that use zenoh and protocol.describe."""
    section = README[README.index("### Watching with plain Zenoh tools"):]
    block = re.search(r"```sh\n(.*?)```", section, re.S).group(1)
    return [ln.strip() for ln in block.splitlines() if ln.strip()]


def test_the_readme_holds_the_generated_block_as_generated():
    out = subprocess.run([sys.executable, "-m", "protocol.describe"], cwd=ROOT, capture_output=True, text=True, timeout=60, env=ENV)
    assert out.returncode == 0, out.stderr
    assert out.stdout == describe.markdown()
    block = describe.readme_block(README)
    assert block is not None, f"README.md has no {describe.BEGIN!r} ... {describe.END!r} block"
    assert block == out.stdout, "README.md's key tables differ from `python -m protocol.describe`: paste its output between the markers"


def test_every_key_kind_and_message_type_is_in_the_tables():
    block = describe.markdown()
    for kind in keys.KINDS:
        assert f"| `{keys.pattern(kind)}` |" in block, kind
    for name, cls in MESSAGE_TYPES.items():
        assert f"\n#### {name}\n" in block
        for field in json_schema(cls)["$defs"][name]["properties"]:
            assert f"| `{field}` |" in block, (name, field)
    assert keys.pattern("distance") == "cellguard/<cell>/robot/<robot>/distance/<shard>"
    assert keys.pattern("alive") == "cellguard/<cell>/alive/<service>/<instance>"
    # a kind without its row is an error, not a silently shorter table
    assert set(keys.ABOUT) == set(keys.KINDS)


def test_the_schema_line_prints_the_recorders_json_schema():
    (line,) = [ln for ln in watch_block() if "protocol.describe" in ln]
    argv = line.split()
    assert argv[:3] == [".venv/bin/python", "-m", "protocol.describe"], line
    out = subprocess.run([sys.executable, *argv[1:]], cwd=ROOT, capture_output=True, text=True, timeout=60, env=ENV)
    assert out.returncode == 0, out.stderr
    name = argv[argv.index("--schema") + 1]
    assert json.loads(out.stdout) == json_schema(MESSAGE_TYPES[name])


def test_the_plain_zenoh_line_prints_a_live_cells_joints(spawn, router):
    (line,) = [ln for ln in watch_block() if "declare_subscriber" in ln]
    assert line.startswith(".venv/bin/python -c ") and "tcp/127.0.0.1:7448" in line and "cellguard/two_arm/**" in line, line
    port = free_port()
    spawn(["sim", TWO_ARM, "--port", port, "--connect", router], name="sim", ready=True)
    spawn(["gateway", TWO_ARM, "--controller", f"127.0.0.1:{port}", "--connect", router], name="gw", ready=True)
    # the README's line as it is, with this test's router and this interpreter
    cmd = line.replace("tcp/127.0.0.1:7448", router).replace(".venv/bin/python", sys.executable, 1)
    p = subprocess.Popen(["bash", "-c", cmd], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
                         start_new_session=True)
    seen: dict[str, JointState] = {}
    try:
        end = time.monotonic() + 60
        while len(seen) < 2 and time.monotonic() < end:
            if not select.select([p.stdout], [], [], 1.0)[0]:
                continue
            row = p.stdout.readline()  # whole lines: the line prints each with flush
            if not row:
                break
            key, _, payload = row.rstrip("\n").partition(" ")
            k = keys.parse(key)
            if k.kind == "joints":
                seen |= {js.robot: js for js in decode(payload, CellJoints).robots}
    finally:
        os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
    assert set(seen) == {"ur5", "ur10"}, p.stderr.read()[-2000:]
    assert all(js.cell == "two_arm" and len(js.positions) == 6 for js in seen.values())

"""The README's "Several hosts" commands are real: each cellguard line parses with the command's own options and
names files that exist, each script and compose file it runs is there; the tests named beside them run them."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys

from conftest import ROOT

README = (ROOT / "README.md").read_text()
SECTION = README[README.index("## Several hosts\n"):README.index("\n## ", README.index("## Several hosts\n") + 1)]
LINES = [ln.strip() for ln in SECTION.splitlines() if ln.startswith("    ") and ln.strip()]
TLS_DIR = "/etc/cellguard/tls"  # the README's OUT folder of make-certs.sh


def commands() -> list[str]:
    out = []
    for ln in LINES:
        ln = re.sub(r"^host [A-Z]: ", "", ln)
        out += [c.strip() for c in ln.split(";") if c.strip() and "..." not in c]
    return out


def test_the_section_has_every_deployment():
    cmds = commands()
    assert any(c.startswith("deploy/container/build.sh") for c in cmds)
    assert any(c.startswith("docker-compose -f deploy/compose.yaml up") for c in cmds)
    assert any(c.startswith("deploy/tls/make-certs.sh") for c in cmds)
    assert any("tls/" in c and c.startswith("cellguard worker") for c in cmds)
    assert any(c.startswith("python bench/fuzz_services.py") for c in cmds)
    for test in ("test_multihost.py", "test_faults.py", "test_containers.py", "test_tls.py", "test_fuzz.py", "test_deploy_docs.py"):
        assert f"tests/{test}" in SECTION and (ROOT / "tests" / test).is_file(), test


def test_every_cellguard_command_parses_and_names_real_files(tmp_path):
    from services.cli import build_parser

    for cmd in commands():
        argv = shlex.split(cmd)
        if argv[0] != "cellguard":
            continue
        args = build_parser(argv[1]).parse_args(argv[1:])
        for path in filter(None, (getattr(args, "config", None), getattr(args, "cell", None))):
            if path.startswith(TLS_DIR):
                # written by make-certs.sh: one per identity, from deploy/zenoh/tls-*.json5
                ident = os.path.basename(path)[: -len(".json5")]
                assert ident in open(ROOT / "deploy" / "tls" / "make-certs.sh").read(), ident
            elif path.endswith((".yaml", ".json5")):
                assert (ROOT / path).is_file(), (cmd, path)


def test_every_script_and_compose_command_is_there():
    for cmd in commands():
        argv = shlex.split(cmd)
        if argv[0].startswith("deploy/"):
            assert os.access(ROOT / argv[0], os.X_OK), argv[0]
        elif argv[0] == "docker-compose":
            assert (ROOT / argv[argv.index("-f") + 1]).is_file() and argv[-1] in ("-d", "stop", "down"), cmd
        elif argv[0] == "python":
            out = subprocess.run([sys.executable, argv[1], "--help"], cwd=ROOT, capture_output=True, text=True, timeout=60)
            assert out.returncode == 0 and "--count" in out.stdout, out.stderr

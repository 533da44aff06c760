"""Scenarios nobody tuned (tests/scenarios.py): variants of the shipped cells, each a closed loop judged by the
oracle over every simulator tick: no contact, and every program whose path is not blocked finishes. Five run here
(four variants and the script's own); `python tests/scenarios.py --scenarios 10` runs ten, the long sweep."""

import subprocess
import sys

import pytest

from conftest import ROOT
from scenarios import run_scenario, variant


@pytest.mark.parametrize("base, seed", [(("two_arm", "panel")[k % 2], 2000 + k) for k in range(4)])
def test_a_variant_nobody_tuned_is_safe_and_finishes(base, seed, tmp_path):
    result, problems = run_scenario(base, seed, tmp_path)
    assert not problems, (result["what"], problems, result["summary"]["robots"])


def test_the_scenarios_script_runs_the_tenth():
    """`python tests/scenarios.py --scenarios N` as the README shows it (one scenario here, seed 2009)."""
    out = subprocess.run([sys.executable, "tests/scenarios.py", "--scenarios", "1", "--seed", "2009"], cwd=ROOT,
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "1 of 1 scenarios passed" in out.stdout


def test_variants_differ_from_the_shipped_cells_and_from_each_other(tmp_path):
    import yaml

    docs = [yaml.safe_load(variant("two_arm", s, tmp_path)[0].read_text()) for s in range(4)]
    times = {tuple(w.get("t") for w in d["robots"][0]["program"]["waypoints"]) for d in docs}
    blocks = {tuple(next(o for o in d["obstacles"] if o["id"] == "block")["pose"]["xyz"]) for d in docs}
    assert len(times) == 4 and len(blocks) == 4
    assert any(len(d["obstacles"]) > 1 for d in docs) and any("priority" in d["robots"][0] for d in docs)

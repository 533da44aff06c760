"""`cellguard bench --quick --json` runs every part end to end on the real processes and prints one JSON object of the
documented shape (numbers here are not judged, only produced), with the checks a benchmark makes itself: the engine's
answers equal the exhaustive loop's (bounds never above it), the recorder loses nothing."""

from __future__ import annotations

import json

import pytest

from conftest import cellguard

NUM = (int, float)


@pytest.fixture(scope="module")
def quick():
    out = cellguard("bench", "--quick", "--json", timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 1, out.stdout[-2000:]  # one JSON object; progress went to stderr
    return json.loads(lines[0])


def test_the_json_has_the_documented_shape(quick):
    assert {"machine", "engine", "loop", "max_rate_hz", "recorder", "scaling", "joints_to_closest"} <= set(quick)
    assert quick["machine"]["cores"] >= 1 and quick["machine"]["cpu"]
    assert set(quick["engine"]) == {"two_arm", "panel"}
    assert set(quick["engine"]["two_arm"]) == {"ur5", "ur10"} and set(quick["engine"]["panel"]) == {"xarm7"}
    for robots in quick["engine"].values():
        for e in robots.values():
            for k in ("median_ms", "p99_ms", "budget_ms", "inexact_share", "exhaustive_median_ms", "speedup"):
                assert isinstance(e[k], NUM) and e[k] >= 0, (k, e)
            assert 0.0 <= e["inexact_share"] <= 1.0
            assert set(e["by_rate"]) == {"100", "250"}
            assert e["by_rate"]["100"]["budget_ms"] == pytest.approx(4.0) and e["by_rate"]["250"]["budget_ms"] == pytest.approx(1.6)
    assert set(quick["loop"]) == {"100", "250", "500"}
    for x in quick["loop"].values():
        assert "error" not in x, x
        if x["commands"]:
            for k in ("p50_ms", "p99_ms", "max_ms"):
                assert isinstance(x[k], NUM) and x[k] > 0, (k, x)
        else:
            # an overloaded machine (500 Hz of a short run on a slow one): no command went out on an override, because
            # the decider held every robot for late data the whole run; no latency to show, and the holds say why
            assert x["p50_ms"] is None and x["held_by_decider"] > 0 and x["held_by_decider"] >= x["cycles"] // 2, x
        assert isinstance(x["held_for_load"], int) and x["held_for_load"] >= 0 and x["cycles"] > 0
        # where the CPU went, per process of the run (the recorder's included), from the run's own summary
        assert {"run", "sim", "gateway", "decider", "recorder", "worker-ur5-0of1", "worker-ur10-0of1"} == set(x["cpu_percent"])
        assert all(v > 0 for v in x["cpu_percent"].values()), x["cpu_percent"]
    assert quick["max_rate_hz"] is None or quick["max_rate_hz"] in (100.0, 250.0, 500.0)
    rec = quick["recorder"]
    assert rec["msgs_per_s"] > 0 and rec["published"] > 0
    assert [s["robots"] for s in quick["scaling"]] == [2, 4, 6, 8]
    for s in quick["scaling"]:
        assert isinstance(s["cpu_per_robot"], NUM) and s["cpu_per_robot"] > 0
        assert s["p99_ms"] is None or s["p99_ms"] > 0


def test_every_engine_answer_equals_the_exhaustive_loop_or_is_a_bound_below_it(quick):
    for robots in quick["engine"].values():
        for rid, e in robots.items():
            assert e["equal"] is True, (rid, e)
            assert all(x["equal"] for x in e["by_rate"].values())
            assert all(x["worst_exact_diff_m"] <= 1e-9 for x in e["by_rate"].values())


def test_the_recorder_loses_nothing(quick):
    assert quick["recorder"]["lost"] == 0 and quick["recorder"]["recorded"] == quick["recorder"]["published"]


def test_bad_arguments_are_errors():
    out = cellguard("bench", "--only", "engine,nothing")
    assert out.returncode == 2 and "unknown parts nothing" in out.stderr
    out = cellguard("bench", "--trace", "/no/such.mcap")
    assert out.returncode == 2 and "no such file" in out.stderr

"""Replay: selection and pacing (pure), then real replays of a recorded trace into a live Zenoh subscriber."""

from __future__ import annotations

import time

import pytest

from protocol import keys
from services.cli import main as cli
from services.replay.core import OUTPUTS, Pacer, Selection, channel_kind, parse_replace
from test_recorder import CELL, MS, T0, run_messages, write_trace

SPAN_S = 0.6


# --- pure -------------------------------------------------------------------------------------


def test_replace_names_services_and_rejects_unknown_ones():
    assert parse_replace("worker,aggregator,decider") == {"distance", "closest", "override"}
    assert parse_replace(["gateway", "sim"]) == {"joints", "command", "sim_truth", "obstacle_pose"}
    assert parse_replace("") == frozenset()
    with pytest.raises(ValueError, match="unknown service 'planner'.*known: gateway"):
        parse_replace("worker,planner")
    assert set(OUTPUTS) == {"gateway", "worker", "aggregator", "decider", "sim"}


def test_selection_by_key_expression_and_kind():
    jk = keys.joints(CELL)
    sel = Selection(["cellguard/two_arm/joints", "cellguard/two_arm/robot/*/closest", "cellguard/two_arm/sim/**"])
    assert sel.keep(jk, "joints") and sel.keep(keys.closest(CELL, "ur10"), "closest") and sel.keep(keys.sim_truth(CELL), "sim_truth")
    assert not sel.keep(keys.override(CELL, "ur5"), "override")
    assert not Selection(["cellguard/two_arm/robot/**"]).keep(jk, "joints")  # the joints are the cell's, no robot's
    everything = Selection([], parse_replace("decider"))
    assert everything.keep(jk, "joints") and not everything.keep(keys.override(CELL, "ur5"), "override")
    assert not everything.keep(keys.alive(CELL, "gateway", "h-1"), "alive")  # liveliness is never replayed
    assert not everything.keep("cellguard/two_arm/viz/closest", channel_kind("cellguard/two_arm/viz/closest", {"kind": "viz"}))
    assert channel_kind(keys.closest(CELL, "ur5")) == "closest"
    assert channel_kind("cellguard/two_arm/lab/notes") == "unknown"


def test_pacer_keeps_log_time_gaps_scaled_by_speed():
    p = Pacer(2.0)
    assert p.due_ns(T0, 1000) == 1000
    assert p.due_ns(T0 + 10 * MS, 5000) == 1000 + 5 * MS
    assert p.due_ns(T0 - 5, 9000) == 1000  # out-of-order log times never go before the start
    fast = Pacer(0.0)
    assert fast.due_ns(T0 + 10**12, 7) == 7


def test_bad_arguments_fail_in_one_line(tmp_path, capsys):
    path = tmp_path / "t.mcap"
    write_trace(path, run_messages(0.05))
    # a trace written without the cell bundle cannot be re-decided offline: said in one line, exit 2
    assert cli(["replay", str(path), "--check"]) == 2
    assert "cell-bundle.json" in capsys.readouterr().err
    assert cli(["replay", str(path), "--replace", "planner"]) == 2
    assert "unknown service 'planner'" in capsys.readouterr().err
    assert cli(["replay", str(tmp_path / "none.mcap")]) == 2
    assert "no such file" in capsys.readouterr().err
    (tmp_path / "junk.mcap").write_bytes(b"junk" * 10)
    assert cli(["replay", str(tmp_path / "junk.mcap")]) == 2
    assert "not an MCAP file" in capsys.readouterr().err


# --- processes --------------------------------------------------------------------------------


@pytest.fixture
def trace(tmp_path):
    msgs = run_messages(SPAN_S)
    path = tmp_path / "trace.mcap"
    write_trace(path, msgs, alive=("gateway", "decider"))
    return path, msgs


class Listener:
    """A test-side subscriber on every key of the cell, collecting (key, payload, encoding, arrival)."""

    def __init__(self, session):
        import zenoh

        self.sub = session.declare_subscriber(keys.everything(CELL), zenoh.handlers.FifoChannel(100_000))
        self.got: list[tuple[str, bytes, str, float]] = []

    def drain(self, proc, timeout=30.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            s = self.sub.try_recv()
            if s is not None:
                self.got.append((str(s.key_expr), s.payload.to_bytes(), str(s.encoding), time.monotonic()))
                continue
            if not proc.alive():
                time.sleep(0.3)  # the last samples may still be in flight
                while (s := self.sub.try_recv()) is not None:
                    self.got.append((str(s.key_expr), s.payload.to_bytes(), str(s.encoding), time.monotonic()))
                return self.got
            time.sleep(0.002)
        raise AssertionError("replay did not finish")

    def close(self):
        self.sub.undeclare()


def test_replay_feeds_a_live_subscriber_in_order_with_the_recorded_payloads(spawn, router, zsession, trace):
    path, msgs = trace
    ls = Listener(zsession)
    started = time.monotonic()
    p = spawn(["replay", path, "--connect", router, "--wait", "5"])
    got = ls.drain(p)
    assert p.p.wait(10) == 0
    out = p.output()
    assert f"replay: {len(msgs)} messages" in out, out
    # everything but the liveliness records, same keys, same bytes, same order, the contract's encoding
    assert [(k, b) for k, b, _, _ in got] == [(k, b) for k, b, _ in msgs]
    assert {e for _, _, e, _ in got} == {"json"}
    joints = [(k, b) for k, b, _, _ in got if k == keys.joints(CELL)]
    assert joints == [(k, b) for k, b, _ in msgs if k == keys.joints(CELL)] and joints
    # original timing: the recorded span is kept (generously: the machine is shared)
    arrival_span = got[-1][3] - got[0][3]
    assert arrival_span > 0.8 * SPAN_S, arrival_span
    assert time.monotonic() - started < 20


def test_only_and_replace_filter_and_speed_zero_is_fast(spawn, router, zsession, trace):
    path, msgs = trace
    ls = Listener(zsession)
    p = spawn(["replay", path, "--speed", "0", "--only", "cellguard/two_arm/joints", "--connect", router, "--wait", "5"])
    got = ls.drain(p)
    assert p.p.wait(10) == 0
    want = [(k, b) for k, b, _ in msgs if k == keys.joints(CELL)]
    assert [(k, b) for k, b, _, _ in got] == want
    assert got[-1][3] - got[0][3] < 0.5 * SPAN_S  # much faster than real time
    assert f"replay: {len(want)} messages" in p.output()

    ls.got = []
    p = spawn(["replay", path, "--speed", "0", "--replace", "worker,aggregator,decider", "--connect", router, "--wait", "5"])
    got = ls.drain(p)
    assert p.p.wait(10) == 0
    kinds = {keys.parse(k).kind for k, _, _, _ in got}
    assert kinds == {"joints", "command", "sim_truth", "obstacle_pose"}
    assert len(got) == sum(1 for k, _, _ in msgs if keys.parse(k).kind in kinds)


def test_replay_of_a_file_cut_by_kill9(spawn, router, zsession, trace, tmp_path):
    path, msgs = trace
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    ls = Listener(zsession)
    p = spawn(["replay", cut, "--speed", "0", "--only", "cellguard/two_arm/robot/ur5/**", "--only", "cellguard/*/sim/truth",
               "--connect", router, "--wait", "5"])
    got = ls.drain(p)
    assert p.p.wait(10) == 0
    want = [(k, b) for k, b, _ in msgs if k.startswith("cellguard/two_arm/robot/ur5/") or k == keys.sim_truth(CELL)]
    assert 0 < len(got) < len(want)
    assert [(k, b) for k, b, _, _ in got] == want[: len(got)]

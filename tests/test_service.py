"""The service shell (services.common.service) on a real Zenoh session, and the gateway's reconnect backoff."""

from __future__ import annotations

import argparse
import signal
import time

import pytest

from conftest import free_port
from protocol import keys
from protocol.messages import ObstaclePose, decode
from services.common.service import Service
from services.gateway.controller_link import BACKOFF_MAX_S, BACKOFF_MIN_S, Backoff


@pytest.fixture
def svc():
    """A shell on its own peer session (listening on a free loopback port, no scouting); signal handlers put back after."""
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    args = argparse.Namespace(config=None, connect=[], listen=[f"tcp/127.0.0.1:{free_port()}"], mode="peer")
    s = Service("testsvc", args, refusals="test service")
    yield s
    if not s.session.is_closed():
        s.close()
    for sig, h in handlers.items():
        signal.signal(sig, h)


def pose(i: int) -> ObstaclePose:
    return ObstaclePose(cell="c", obstacle="box", stamp_ns=i, position=(0.0, 0.0, float(i)), orientation=(0.0, 0.0, 0.0, 1.0))


def wait_for(cond, timeout=5.0):
    end = time.monotonic() + timeout
    while not cond() and time.monotonic() < end:
        time.sleep(0.01)
    return cond()


def test_clock_is_wall_time_advancing_with_the_monotonic_clock(svc):
    a, m = svc.clock(), time.monotonic_ns()
    assert abs(a - time.time_ns()) < 1_000_000_000
    time.sleep(0.01)
    assert svc.clock() - a == pytest.approx(time.monotonic_ns() - m, abs=2_000_000)


def test_samples_reach_their_handlers_in_order_and_in_batches(svc):
    key = keys.obstacle_pose("c", "box")
    got, other = [], []
    svc.subscribe(key, lambda s: got.append(decode(s.payload.to_bytes(), ObstaclePose).stamp_ns))
    svc.subscribe(keys.obstacle_pose("c", "other"), other.append)
    time.sleep(0.2)
    for i in range(5):
        svc.out.put(key, pose(i))
    assert wait_for(lambda: svc.inbox._q.qsize() == 5)
    assert svc.take(0.5, batch=2) == 2
    assert got == [0, 1]
    assert svc.take(0.5) == 3
    assert got == [0, 1, 2, 3, 4] and other == []
    assert svc.take(0.01) == 0


def test_stamped_subscription_passes_the_arrival_time(svc):
    key = keys.obstacle_pose("c", "box")
    got = []
    svc.subscribe(key, lambda s, arrival: got.append(arrival), stamp=True)
    time.sleep(0.2)
    before = time.time_ns()
    svc.out.put(key, pose(1))
    assert svc.take(2.0) == 1
    assert got and got[0] >= before


def test_alive_declares_the_liveliness_token_until_close(svc):
    svc.alive("c", "host-1")
    replies = list(svc.session.liveliness().get(keys.all_alive("c"), timeout=2.0))
    assert [str(r.ok.key_expr) for r in replies if r.ok is not None] == [keys.alive("c", "testsvc", "host-1")]
    svc.close()
    assert svc.session.is_closed()


def test_log_and_refusals_are_rate_limited_and_counted(svc, capsys):
    for _ in range(3):
        svc.log("noise", "testsvc: something odd")
    for _ in range(2):
        svc.refuse("malformed", "c/x", "bad bytes")
    svc.refuse("key", "c/y", "wrong key")
    err = capsys.readouterr().err.splitlines()
    assert err == ["testsvc: something odd", "test service rejected a sample on c/x (malformed): bad bytes",
                   "test service rejected a sample on c/y (key): wrong key"]
    assert svc.refusals.total == 3
    assert svc.refusals.summary() == "test service: rejected 3 inputs (key 1, malformed 2)"


def test_run_turns_until_stopped_then_finishes_then_closes(svc):
    turns, order = [], []

    def turn():
        turns.append(1)
        if len(turns) == 3:
            signal.raise_signal(signal.SIGTERM)  # the shell's handler sets the stop flag

    svc.run(turn, lambda: order.append(svc.session.is_closed()))
    assert len(turns) == 3 and order == [False]
    assert svc.session.is_closed()


def test_run_closes_when_the_turn_fails(svc):
    def turn():
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        svc.run(turn)
    assert svc.session.is_closed()


def test_backoff_doubles_up_to_the_most_and_starts_over_once_connected():
    b = Backoff()
    assert b.due(0)
    waits = []
    now = 0
    for _ in range(8):
        b.failed(now)
        waits.append((b.retry_at - now) / 1e9)
        assert not b.due(now) and b.due(b.retry_at)
    assert waits[:3] == [BACKOFF_MIN_S, 2 * BACKOFF_MIN_S, 4 * BACKOFF_MIN_S]
    assert max(waits) == BACKOFF_MAX_S and waits[-1] == BACKOFF_MAX_S
    b.worked()
    b.failed(now)
    assert (b.retry_at - now) / 1e9 == BACKOFF_MIN_S

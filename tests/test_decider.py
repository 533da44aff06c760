"""Decider core: equation (1) branch by branch, the three laws, policy 2 (both forms), HOLD latch and release, bad data, determinism."""

from __future__ import annotations

import dataclasses
import math

import msgspec
import pytest

import factories
from protocol.messages import Closest, Override, encode
from services.decider.core import (
    RECOVERY_FLOOR,
    RESTART_VALUE,
    Decider,
    braking_d_max,
    is_approaching,
    paper_d_max,
    separation_speeds,
    zone_ratio,
)
from protocol.keys import all_resume, parse, resume as resume_key
from protocol.messages import Resume, decode

MS = 1_000_000
T0 = 10**12  # controller stamp of cycle 0
LAT = 3 * MS  # joint stamp -> decider arrival


@pytest.fixture(scope="module")
def cell(service_cell):
    return service_cell


@pytest.fixture(scope="module")
def paper_cell(cell):
    """The cell polled at the paper's 46 ms cycle."""
    return dataclasses.replace(cell, rate_hz=1 / 0.046)


def with_policy(cell, **kw):
    return dataclasses.replace(cell, policy=dataclasses.replace(cell.policy, **kw))


def closest(d, speed=0.0, cycle=0, stamp_ns=None, **kw):
    """factories.closest of ``cycle``, stamped at 250 Hz from T0 unless ``stamp_ns`` is given."""
    return factories.closest(d, speed, cycle=cycle, stamp_ns=T0 + cycle * 4 * MS if stamp_ns is None else stamp_ns, **kw)


class Feed:
    """Feeds one robot's Closest messages at a fixed period; returns the single Override of each."""

    def __init__(self, dec: Decider, period_ns: int = 4 * MS, robot: str = "ur5"):
        self.dec, self.period, self.robot = dec, period_ns, robot
        self.cycle = 0

    def stamp(self):
        return T0 + self.cycle * self.period

    def __call__(self, d, speed=0.0, **kw) -> Override:
        msg = closest(d, speed, cycle=self.cycle, stamp_ns=self.stamp(), robot=self.robot, **kw)
        out = self.dec.on_closest(msg, self.stamp() + LAT)
        self.cycle += 1
        assert len(out) == 1 and out[0].robot == self.robot and out[0].cycle == msg.cycle
        return out[0]


# --- equation (1), branch by branch (paper law: one factor per cycle) ------------


def test_eq1_inside_the_zone_approaching_multiplies_by_the_zone_ratio(cell):
    f = Feed(Decider(cell, "constant", "paper", start_value=1.0))
    o1 = f(0.3, 0.2)
    r1 = (0.3 - 0.02) / (0.45 - 0.02)
    assert o1.value == pytest.approx(r1, abs=1e-15) and o1.reason == "warning" and o1.approaching and not o1.hold
    o2 = f(0.2, 0.2)
    assert o2.value == pytest.approx(r1 * (0.2 - 0.02) / 0.43, abs=1e-15)
    assert (o2.d_min, o2.d_max, o2.distance, o2.policy, o2.law) == (0.02, 0.45, 0.2, "constant", "paper")


def test_eq1_at_or_beyond_d_max_the_override_is_kept_at_full_speed(cell):
    f = Feed(Decider(cell, "constant", "paper", start_value=1.0))
    for d in (0.45, 0.8, 3.0):
        o = f(d, 0.5)  # approaching, but outside the zone
        assert o.value == 1.0 and o.reason == "clear" and not o.hold and o.approaching


def test_eq1_at_or_below_d_min_the_robot_holds(cell):
    for d in (0.02, 0.01, 0.0):
        f = Feed(Decider(cell, "constant", "paper", start_value=1.0))
        o = f(d, 0.0)
        assert (o.value, o.hold, o.reason) == (0.0, True, "hold")


def test_eq1_receding_recovers_by_the_constant_up_to_one(cell):
    f = Feed(Decider(cell, "constant", "paper", start_value=1.0))
    v = f(0.2, 0.3).value
    o = f(0.25, -0.3)
    assert o.value == pytest.approx(v * 1.1, abs=1e-15) and o.reason == "receding" and not o.approaching
    for _ in range(60):
        o = f(0.3, -0.3)
    assert o.value == 1.0


def test_an_override_lowered_in_the_zone_recovers_once_clear_of_it(cell):
    # Eq. (1) literally keeps vo at d >= d_max; we recover there (the paper's Fig. 8 saturates to 100 %).
    f = Feed(Decider(cell, "constant", "paper", start_value=1.0))
    v = f(0.1, 0.3).value
    o = f(0.5, 0.0)
    assert o.reason == "clear" and o.value == pytest.approx(v * 1.1, abs=1e-15)


def test_recovery_from_almost_zero_starts_at_the_floor(cell):
    f = Feed(Decider(cell, "constant", "paper", start_value=1.0))
    for _ in range(30):
        v = f(0.03, 0.01).value
    assert v < 1e-20
    assert f(0.03, -0.01).value == pytest.approx(RECOVERY_FLOOR * 1.1, abs=1e-15)


def test_zone_ratio_and_d_max_helpers():
    assert zone_ratio(0.02, 0.02, 0.45) == 0.0 and zone_ratio(0.45, 0.02, 0.45) == 1.0
    assert zone_ratio(0.235, 0.02, 0.45) == pytest.approx(0.5)
    assert zone_ratio(-1, 0.02, 0.45) == 0.0 and zone_ratio(9, 0.02, 0.45) == 1.0


# --- laws -------------------------------------------------------------------------


def test_rate_independent_law_at_t_ref_equals_the_paper_law(paper_cell):
    a = Feed(Decider(paper_cell, "constant", "rate_independent", start_value=1.0), period_ns=46 * MS)
    b = Feed(Decider(paper_cell, "constant", "paper", start_value=1.0), period_ns=46 * MS)
    for _ in range(3):
        assert a(0.3, 0.2).value == pytest.approx(b(0.3, 0.2).value, rel=1e-12)
    a2 = Feed(Decider(paper_cell, "constant", "rate_independent", start_value=1.0), period_ns=46 * MS)
    r3, r2 = zone_ratio(0.3, 0.02, 0.45), zone_ratio(0.2, 0.02, 0.45)
    assert a2(0.3, 0.2).value == pytest.approx(r3, rel=1e-12)
    # Approaching at both ends of the interval, the ratio is that of the interval: the geometric mean.
    assert a2(0.2, 0.2).value == pytest.approx(r3 * math.sqrt(r3 * r2), rel=1e-12)
    # The first sample after approaching keeps the last reduction for its interval; then recovery.
    v = a2(0.25, -0.2).value
    assert v == pytest.approx(r3 * math.sqrt(r3 * r2) * r2, rel=1e-12)
    assert a2(0.3, -0.2).value == pytest.approx(v * 1.1, rel=1e-12)


def test_rate_independent_law_scales_the_exponent_by_dt_over_t_ref(paper_cell):
    f = Feed(Decider(paper_cell, "constant", "rate_independent", start_value=1.0), period_ns=23 * MS)
    f(1.0)
    r = (0.3 - 0.02) / 0.43
    assert f(0.3, 0.2).value == pytest.approx(r ** 0.5, rel=1e-12)
    v = f(0.3, 0.2).value
    assert v == pytest.approx(r, rel=1e-12)
    v = f(0.3, -0.2).value
    assert v == pytest.approx(r * r ** 0.5, rel=1e-12)  # the interval since the approaching sample
    assert f(0.3, -0.2).value == pytest.approx(v * 1.1 ** 0.5, rel=1e-12)


def _trajectory(cell, law, rate_hz, t_end=2.0):
    """Override over time for one motion (approach at 0.2 m/s into the zone, then recede), sampled at rate_hz."""
    dec = Decider(with_policy(cell, deadline_s=0.2), "constant", law, start_value=1.0)
    period = int(round(1e9 / rate_hz))
    out = {}
    k = 0
    while k * period <= t_end * 1e9:
        t = k * period / 1e9
        if t < 0.8:
            d, s = 0.5 - 0.2 * t, 0.2
        else:
            d, s = 0.34 + 0.1 * (t - 0.8), -0.1
        stamp = T0 + k * period
        out[k * period] = dec.on_closest(closest(d, s, cycle=k, stamp_ns=stamp), stamp + LAT)[0].value
        k += 1
    return out


def test_the_same_motion_gives_the_same_override_trajectory_at_25_and_500_hz(cell):
    slow, fast = _trajectory(cell, "rate_independent", 25), _trajectory(cell, "rate_independent", 500)
    common = sorted(set(slow) & set(fast))
    assert len(common) == 51
    assert min(slow.values()) < 0.6  # the motion does reach well into the zone
    worst = max(abs(slow[t] - fast[t]) for t in common)
    assert worst < 0.015, worst
    assert max(abs(slow[t] / fast[t] - 1) for t in common) < 0.02
    # The literal per-cycle law does not: at 500 Hz it decays ~20 times faster.
    p_slow, p_fast = _trajectory(cell, "paper", 25), _trajectory(cell, "paper", 500)
    assert max(abs(p_slow[t] - p_fast[t]) for t in common) > 0.3


def test_dt_comes_from_the_joint_stamps_not_from_arrival_times(cell):
    a, b = Decider(cell, start_value=1.0), Decider(cell, start_value=1.0)
    for k, (d, s) in enumerate([(0.5, 0.2), (0.4, 0.2), (0.3, 0.2), (0.3, -0.1), (0.35, -0.1)]):
        m = closest(d, s, cycle=k)
        va = a.on_closest(m, m.stamp_ns + LAT)[0]
        vb = b.on_closest(m, m.stamp_ns + LAT + (k * 7 % 5) * MS)[0]  # arrival jitter
        assert va.value == vb.value


def test_linear_law_is_memoryless_inside_the_zone_with_bounded_recovery(cell):
    f = Feed(Decider(cell, "constant", "linear", start_value=1.0), period_ns=10 * MS)
    r = zone_ratio(0.2, 0.02, 0.45)
    assert f(0.2, 0.2).value == pytest.approx(r)  # drops at once
    assert f(0.3, 0.2).value == pytest.approx(r + 0.01)  # rising toward r(0.3): at most 1/s * 10 ms
    f(0.05, 0.2)
    assert f(0.2, 0.2).value == pytest.approx(zone_ratio(0.05, 0.02, 0.45) + 0.01)
    o = f(0.3, -0.2)  # receding: back toward 1, bounded
    assert o.reason == "receding" and o.value == pytest.approx(zone_ratio(0.05, 0.02, 0.45) + 0.02)
    values = [f(1.0).value for _ in range(150)]
    assert all(b - a <= 0.01 + 1e-12 for a, b in zip(values, values[1:])) and values[-1] == 1.0


# --- policy 2 ----------------------------------------------------------------------


def test_adaptive_d_max_is_floored_at_d_bar_grows_with_speed_and_is_capped(cell):
    dec = Decider(cell, "adaptive")
    dm = [dec.d_max_for(closest(0.5, 0.0, link_speed=v)) for v in (0.0, 0.5, 1.0, 1.2, 1.3, 1.4, 2.0, 5.0)]
    assert dm[0] == dm[1] == dm[2] == 0.3  # d_bar
    assert 0.3 < dm[3] < dm[4] < dm[5] <= 0.45
    assert dm[6] == dm[7] == 0.45  # policy-1 d_max
    v, a, j = 1.2, 3.0, 30.0  # ur5 braking
    assert dm[3] == pytest.approx(v * v / (2 * a) + v * a / (2 * j) + v * 0.02 + 0.02)
    assert braking_d_max(1.2, 2.5, 25.0, 0.02, 0.02, 0.3, 0.45) > dm[3]  # the ur10 brakes softer
    assert dec.d_max_for(closest(0.5, 0.0, robot="ur10", link_speed=1.2)) == braking_d_max(1.2, 2.5, 25.0, 0.02, 0.02, 0.3, 0.45)


def test_adaptive_uses_the_larger_of_link_speed_and_witness_speed(cell):
    dec = Decider(cell, "adaptive")
    assert dec.d_max_for(closest(0.5, -1.3, link_speed=0.1)) == dec.d_max_for(closest(0.5, 0.0, link_speed=1.3))


def test_adaptive_zone_follows_eq1_with_its_own_d_max(cell):
    slow = Feed(Decider(cell, "adaptive", "paper", start_value=1.0))
    o = slow(0.35, 0.2)  # d_max = d_bar = 0.3 at this speed: outside the zone
    assert o.reason == "clear" and o.value == 1.0 and o.d_max == 0.3 and o.policy == "adaptive"
    fast = Feed(Decider(cell, "adaptive", "paper", start_value=1.0))
    o = fast(0.35, 1.5)
    assert o.reason == "warning" and o.d_max == 0.45 and o.value == pytest.approx(zone_ratio(0.35, 0.02, 0.45))


def test_adaptive_paper_reproduces_the_printed_formula_with_measured_accel_and_jerk(cell):
    dec = Decider(cell, "adaptive_paper")
    v, a, j = 2.0, 5.0, 40.0
    got = dec.d_max_for(closest(0.5, 0.0, link_speed=v, link_accel=-a, link_jerk=j))
    assert got == pytest.approx(v / (2 * a) + v * a / (2 * j)) == paper_d_max(v, a, j, 0.3, 0.45)
    assert 0.3 < got < 0.45
    # Zero (or near-zero) measured accel and jerk fall back to the robot's braking capability.
    guarded = dec.d_max_for(closest(0.5, 0.0, link_speed=1.0, link_accel=0.0, link_jerk=0.0))
    assert guarded == paper_d_max(1.0, 3.0, 30.0, 0.3, 0.45) and math.isfinite(guarded)
    o = Feed(dec)(0.5, 0.0, link_speed=1.0)
    assert o.policy == "adaptive_paper" and o.d_max == guarded


# --- approaching --------------------------------------------------------------------


def test_own_link_receding_while_the_other_approaches_is_not_slowed(cell):
    m = closest(0.3, -0.1, other_speed=0.5)  # the gap closes at 0.4 m/s, by the other robot alone
    own, rel = separation_speeds(m)
    assert own == pytest.approx(-0.1) and rel == pytest.approx(0.4)
    assert not is_approaching(m) and is_approaching(m, "relative")
    f = Feed(Decider(cell, "constant", "paper", start_value=0.5))
    o = f(0.3, -0.1, other_speed=0.5)
    assert not o.approaching and o.reason == "receding" and o.value == pytest.approx(0.55)
    # The relative mode slows it anyway (and can leave two robots holding each other).
    g = Feed(Decider(cell, "constant", "paper", approach="relative", start_value=0.5))
    o = g(0.3, -0.1, other_speed=0.5)
    assert o.approaching and o.reason == "warning" and o.value < 0.5


def test_own_link_approaching_is_slowed_in_both_modes(cell):
    for mode in ("own", "relative"):
        o = Feed(Decider(cell, "constant", "paper", approach=mode, start_value=1.0))(0.3, 0.2)
        assert o.approaching and o.reason == "warning" and o.value < 1.0


def test_closing_speeds_within_the_deadband_are_not_approaching(cell):
    assert not is_approaching(closest(0.3, 0.0009))
    assert is_approaching(closest(0.3, 0.0011))
    assert not is_approaching(closest(0.3, 0.004), deadband=0.005)


def test_coincident_witness_points_fall_back_to_any_motion(cell):
    m = msgspec.structs.replace(closest(0.0, 0.0), point_velocity=(0.0, 0.2, 0.0), approach_speed=0.0)
    assert separation_speeds(m)[0] is None and is_approaching(m)
    assert not is_approaching(msgspec.structs.replace(m, point_velocity=(0.0, 0.0, 0.0)))


# --- HOLD latch -----------------------------------------------------------------------


def test_hold_is_latched_and_released_above_d_min_plus_hysteresis_when_not_approaching(cell):
    f = Feed(Decider(cell, start_value=1.0))
    assert f(0.015).hold
    assert f(0.03).hold  # above d_min, within the hysteresis
    o = f(0.045, 0.05)  # beyond the hysteresis but approaching
    assert o.hold and o.reason == "hold" and o.value == 0.0
    o = f(0.045, -0.01)
    assert not o.hold and o.value == RESTART_VALUE and o.reason == "receding"
    values = [f(0.5).value for _ in range(400)]  # 1.6 s at 250 Hz
    assert values[0] > RESTART_VALUE and all(b >= a for a, b in zip(values, values[1:]))
    assert all(b / a <= 1.1 ** (4 / 46) + 1e-12 for a, b in zip(values, values[1:])) and values[-1] == 1.0
    assert values[200] < 1.0  # ~1.1 s from 0.1 to 1


def test_manual_resume_cell_releases_only_by_command(cell):
    dec = Decider(with_policy(cell, auto_resume=False), start_value=1.0)
    f = Feed(dec)
    assert f(0.01).hold
    for _ in range(5):
        o = f(0.5, -0.1)
        assert o.hold and o.reason == "hold" and o.value == 0.0
    out = dec.resume("ur5", f.stamp())
    assert len(out) == 1 and not out[0].hold and out[0].reason == "command" and out[0].value == RESTART_VALUE
    assert out[0].cycle == f.cycle - 1
    o = f(0.5)
    assert not o.hold and RESTART_VALUE < o.value < 0.2
    assert dec.resume("ur5", f.stamp()) == []  # not held: nothing to do


def test_resume_is_refused_at_or_below_d_min_and_with_bad_data(cell):
    dec = Decider(with_policy(cell, auto_resume=False), start_value=1.0)
    f = Feed(dec)
    f(0.01)
    out = dec.resume("ur5", f.stamp())
    assert out[0].hold and out[0].reason == "hold"
    f(0.3, complete=False)
    out = dec.resume("ur5", f.stamp())
    assert out[0].hold and out[0].reason == "incomplete"
    f(0.3)
    late = f.stamp() + 10 * dec.deadline_ns
    assert dec.resume("ur5", late)[0].hold  # the data it would resume on is too old


def test_resend_of_one_resume_request_releases_once(cell):
    dec = Decider(with_policy(cell, auto_resume=False), start_value=1.0)
    f = Feed(dec)
    f(0.01)
    f(0.3)
    req = Resume(cell="two_arm", robot="ur5", stamp_ns=123, source="test")
    assert not dec.on_resume(req, f.stamp())[0].hold
    f(0.01)
    f(0.3)
    assert dec.on_resume(req, f.stamp()) == []  # the same request again: no second release
    assert f(0.3).hold
    assert not dec.on_resume(msgspec.structs.replace(req, stamp_ns=124), f.stamp())[0].hold


def test_resume_wire_message_and_keys():
    req = Resume(cell="two_arm", robot="ur5", stamp_ns=5, source="op")
    assert decode(encode(req), Resume) == req
    assert resume_key("two_arm", "ur5") == "cellguard/two_arm/robot/ur5/resume"
    assert all_resume("two_arm") == "cellguard/two_arm/robot/*/resume"
    k = parse("cellguard/two_arm/robot/ur5/resume")
    assert (k.cell, k.kind, k.robot) == ("two_arm", "resume", "ur5")
    from protocol.errors import ProtocolError

    for bad in (b"{", b'{"cell": "two_arm"}', b'{"schema_version": 9, "cell": "c", "robot": "r", "stamp_ns": 1, "source": "s"}'):
        with pytest.raises(ProtocolError):
            decode(bad, Resume)
    assert parse("cellguard/two_arm/robot/ur5/override").kind == "override"


# --- bad, stale and missing data ---------------------------------------------------------


def test_incomplete_input_holds_and_good_data_restarts_low(cell):
    f = Feed(Decider(cell, start_value=1.0))
    assert f(1.0).value == 1.0
    o = f(1.0, complete=False)
    assert (o.hold, o.value, o.reason) == (True, 0.0, "incomplete")
    o = f(1.0)
    assert not o.hold and o.value == RESTART_VALUE and o.reason == "clear"


def test_an_incomplete_closest_with_a_placeholder_stamp_does_not_disturb_dt(cell):
    f = Feed(Decider(cell, start_value=1.0))
    f(0.3, 0.2)
    hole = closest(0.0, cycle=f.cycle, stamp_ns=0, complete=False)  # the aggregator's "no joints" form
    assert dec_hold(f.dec.on_closest(hole, f.stamp() + LAT))
    f.cycle += 1
    assert f(0.3, 0.0).value == RESTART_VALUE
    o = f(0.3, 0.2)
    assert o.value == pytest.approx(RESTART_VALUE * zone_ratio(0.3, 0.02, 0.45) ** (4 / 46), rel=1e-12)


def dec_hold(out):
    return len(out) == 1 and out[0].hold and out[0].reason == "incomplete"


def test_non_finite_numbers_count_as_incomplete(cell):
    f = Feed(Decider(cell, start_value=1.0))
    o = f(float("nan"))
    assert o.hold and o.reason == "incomplete" and math.isfinite(o.distance)
    encode(o)  # publishable


def test_out_of_order_and_repeated_input_is_stale_and_holds_on_the_newest_cycle(cell):
    dec = Decider(cell, start_value=1.0)
    m5, m4 = closest(1.0, cycle=5), closest(1.0, cycle=4)
    assert not dec.on_closest(m5, m5.stamp_ns + LAT)[0].hold
    o = dec.on_closest(m4, m5.stamp_ns + 2 * LAT)[0]
    assert (o.hold, o.reason, o.cycle) == (True, "stale", 5)
    o = dec.on_closest(m5, m5.stamp_ns + 2 * LAT)[0]
    assert (o.hold, o.reason) == (True, "stale")
    m6 = closest(1.0, cycle=6)
    o = dec.on_closest(m6, m6.stamp_ns + LAT)[0]
    assert not o.hold and o.value == RESTART_VALUE


def test_input_older_than_the_max_age_is_stale(cell):
    dec = Decider(cell, start_value=1.0)  # the cell's max_pose_age_s: 0.1 s
    m = closest(1.0, cycle=1)
    o = dec.on_closest(m, m.stamp_ns + 150 * MS)[0]
    assert (o.hold, o.reason) == (True, "stale")
    off = Decider(cell, start_value=1.0, max_age_s=0)
    assert not off.on_closest(m, m.stamp_ns + 150 * MS)[0].hold


def test_a_restarted_gateway_counting_cycles_from_zero_is_not_stale(cell):
    dec = Decider(cell, start_value=1.0)
    a = closest(1.0, cycle=9000)
    b = closest(1.0, cycle=0, stamp_ns=a.stamp_ns + 2 * 10**9)
    dec.on_closest(a, a.stamp_ns + LAT)
    o = dec.on_closest(b, b.stamp_ns + LAT)[0]
    assert o.reason != "stale" and o.cycle == 0


def test_no_input_within_the_deadline_holds_every_robot(cell):
    dec = Decider(cell, start_value=1.0, start_ns=T0)
    assert dec.deadline_ns == 20 * MS
    assert dec.tick(T0 + 20 * MS) == []
    out = dec.tick(T0 + 21 * MS)
    assert [(o.robot, o.hold, o.reason, o.value, o.cycle) for o in out] == [("ur5", True, "deadline", 0.0, 0), ("ur10", True, "deadline", 0.0, 0)]
    assert dec.tick(T0 + 30 * MS) == []  # once per deadline, not every tick
    assert len(dec.tick(T0 + 42 * MS)) == 2


def test_deadline_after_data_carries_the_last_cycle_and_never_raises(cell):
    dec = Decider(cell, start_value=1.0)
    m = closest(0.3, 0.2, cycle=7)
    v = dec.on_closest(m, m.stamp_ns + LAT)[0].value
    t = m.stamp_ns + LAT
    assert dec.tick(t + 20 * MS) == []
    (o,) = dec.tick(t + 21 * MS)[:1]
    assert (o.robot, o.cycle, o.hold, o.reason, o.distance) == ("ur5", 7, True, "deadline", 0.3)
    m2 = closest(0.3, 0.0, cycle=8, stamp_ns=t + 30 * MS)
    o = dec.on_closest(m2, m2.stamp_ns + LAT)[0]
    assert not o.hold and o.value == RESTART_VALUE < v


def test_deadline_is_at_least_two_cycles_of_the_cell(cell):
    slow = dataclasses.replace(cell, rate_hz=25.0)
    assert Decider(slow).deadline_s == pytest.approx(0.08)
    assert Decider(slow, deadline_s=0.01).deadline_s == 0.01  # an explicit deadline is taken as given


def test_foreign_cell_or_robot_is_refused(cell):
    dec = Decider(cell)
    with pytest.raises(ValueError, match="cell"):
        dec.on_closest(closest(1.0, cell="other"), T0)
    with pytest.raises(ValueError, match="robot"):
        dec.on_closest(closest(1.0, robot="ur3"), T0)
    with pytest.raises(ValueError):
        dec.resume("ur3", T0)
    with pytest.raises(ValueError):
        Decider(cell, "bogus")
    with pytest.raises(ValueError):
        Decider(cell, law="bogus")


def test_bad_data_never_raises_the_override(cell):
    faults = [dict(complete=False), dict(stale=True), dict(deadline=True)]
    for fault in faults:
        dec = Decider(cell, start_value=1.0)
        f = Feed(dec)
        before = f(0.3, 0.2).value
        if fault.get("stale"):
            o = dec.on_closest(closest(0.3, cycle=0), f.stamp())[0]
        elif fault.get("deadline"):
            o = dec.tick(f.stamp() + 10 * dec.deadline_ns)[0]
        else:
            o = f(0.3, complete=False)
        assert o.hold and o.value == 0.0
        assert f(0.3).value <= min(before, RESTART_VALUE)


# --- determinism --------------------------------------------------------------------------


def _scenario(cell):
    dec = Decider(cell, "adaptive", start_value=1.0)
    out = []
    t = T0
    for k in range(600):
        t += (4 + k % 3) * MS
        for robot in dec.robots:
            if (k + len(robot)) % 97 == 0:
                continue  # a dropped message
            d = 0.25 + 0.2 * math.sin(k / 37.0 + len(robot))
            s = 0.4 * math.cos(k / 37.0 + len(robot))
            m = closest(d, s, cycle=k, stamp_ns=t, robot=robot, link_speed=abs(s) + 0.6, complete=k % 211 != 5)
            m = msgspec.structs.replace(m, max_speed=abs(s) + 0.6)
            out += dec.on_closest(m, t + LAT + (k % 5) * MS)
        if k == 300:
            out += dec.resume("ur5", t)
        if k % 150 == 149:
            t += 60 * MS  # a gap: every robot past its deadline
        if k % 150 == 70:
            t += 12 * MS
            out += dec.tick(t)  # late, within the deadline: decided on the motion bound
        out += dec.tick(t + 4 * MS)
    return [encode(o) for o in out]


def test_the_same_inputs_give_bit_identical_overrides(cell):
    a, b = _scenario(cell), _scenario(cell)
    assert len(a) > 1000 and a == b
    reasons = {msgspec.json.decode(x)["reason"] for x in a}
    assert reasons >= {"warning", "receding", "clear", "incomplete", "deadline", "late"}


def test_good_data_after_a_fault_never_restores_more_than_before(cell):
    """A robot slowed to a crawl, then held for an incomplete cycle, comes back at its crawl, not at the restart value."""
    dec = Decider(cell, "constant", "rate_independent", start_ns=0)
    t = 0
    kw = dict(cell=cell.name, link="tool", other="ur10:tool")
    value = None
    for cycle in range(1, 40):
        t += 4_000_000
        value = dec.on_closest(factories.closest(0.2, 0.2, cycle=cycle, stamp_ns=t, **kw), t)[0].value
    assert value < 0.01  # approaching inside the zone: slowed right down
    t += 4_000_000
    hole = factories.closest(0.0, cycle=40, stamp_ns=t, other_point=(0.2, 0.0, 0.0), missing=("0of1",), complete=False, **kw)
    held = dec.on_closest(hole, t)[0]
    assert held.hold and held.reason == "incomplete"
    t += 4_000_000
    back = dec.on_closest(factories.closest(0.2, cycle=41, stamp_ns=t, **kw), t)[0]
    assert not back.hold and back.value <= value * 1.2 + 1e-12


# --- self-collision: the robot's own closest pair, with its own zone -----------------

def with_self(msg: Closest, d: float, closing: float) -> Closest:
    """``msg`` with a self pair (forearm vs the robot's own tool) ``d`` apart, closing at ``closing`` m/s."""
    from protocol.messages import SelfPair

    sp = SelfPair(distance=d, link="forearm_link", other=f"{msg.robot}:tool", point=(0.0, 0.0, 0.0), other_point=(0.0, d, 0.0),
                  point_velocity=(0.0, closing, 0.0), other_velocity=(0.0, 0.0, 0.0), approach_speed=closing)
    return msgspec.structs.replace(msg, self_pair=sp)


def test_a_self_pair_inside_its_zone_slows_the_robot_and_is_named_while_the_world_is_clear(cell):
    dec = Decider(cell, "constant", "linear", start_ns=T0, start_value=1.0)
    p = cell.policy
    d_zone = dec.self_zone("ur5", 0.1)
    assert p.self_d_max < d_zone < p.d_max  # grows with the closing speed, far below the other zone
    d = (p.self_d_min + d_zone) / 2
    out = dec.on_closest(with_self(closest(1.0), d, 0.1), T0 + LAT)[0]
    assert out.reason == "warning" and out.cause == "ur5:tool" and not out.hold
    assert out.distance == d and out.d_min == p.self_d_min and out.d_max == pytest.approx(d_zone)
    assert out.value == pytest.approx(zone_ratio(d, p.self_d_min, d_zone))
    # the same pair receding: not slowed (the override recovers)
    back = dec.on_closest(with_self(closest(1.0, cycle=1), d, -0.1), T0 + 4 * MS + LAT)[0]
    assert back.reason == "clear" and back.value > out.value


def test_a_self_pair_at_self_d_min_holds_and_releases_only_clear_of_it(cell):
    dec = Decider(cell, "constant", "linear", start_ns=T0, start_value=1.0)
    p = cell.policy
    held = dec.on_closest(with_self(closest(1.0), p.self_d_min, 0.05), T0 + LAT)[0]
    assert held.hold and held.reason == "hold" and held.cause == "ur5:tool"
    still = dec.on_closest(with_self(closest(1.0, cycle=1), p.self_d_min + 0.001, 0.0), T0 + 4 * MS + LAT)[0]
    assert still.hold  # inside the hysteresis
    free = dec.on_closest(with_self(closest(1.0, cycle=2), p.self_d_max + 0.01, 0.0), T0 + 8 * MS + LAT)[0]
    assert not free.hold and free.value > 0.0


def test_the_pair_nearer_its_own_limit_governs(cell):
    p = cell.policy
    # the world inside its zone (approaching), the own pair barely inside its own: the world governs
    dec = Decider(cell, "constant", "linear", start_ns=T0, start_value=1.0)
    d_world = p.d_min + 0.1 * (p.d_max - p.d_min)
    out = dec.on_closest(with_self(closest(d_world, 0.2), dec.self_zone("ur5", 0.01) - 1e-4, 0.01), T0 + LAT)[0]
    assert out.cause == "ur10:forearm_link" and out.distance == d_world
    assert out.value == pytest.approx(zone_ratio(d_world, p.d_min, p.d_max))
    # a self pair at its d_min holds even with the world clear; a world contact holds whatever the self pair
    dec = Decider(cell, "constant", "linear", start_ns=T0, start_value=1.0)
    assert dec.on_closest(with_self(closest(1.0), 0.0, 0.0), T0 + LAT)[0].hold
    dec = Decider(cell, "constant", "linear", start_ns=T0, start_value=1.0)
    out = dec.on_closest(with_self(closest(0.0), 0.05, 0.0), T0 + LAT)[0]
    assert out.hold and out.cause == "ur10:forearm_link"


def test_adaptive_zone_grows_with_the_age_of_the_data(cell):
    """Policy 2: the data's age when decided on adds to the reaction time, so a slow link widens the zone."""
    dec = Decider(cell, "adaptive", "linear", start_ns=T0, max_age_s=0)
    msg = closest(0.4, 0.0, link_speed=1.3)  # a zone between d_bar and d_max: neither floor nor cap
    fresh = dec.d_max_for(msg, msg.stamp_ns + 1 * MS)
    late = dec.d_max_for(msg, msg.stamp_ns + 11 * MS)
    p = cell.policy
    assert fresh == braking_d_max(1.3, 3.0, 30.0, p.reaction_time + 0.001, p.cushion, p.d_bar, p.d_max)
    assert p.d_bar < fresh < late < p.d_max
    assert late - fresh == pytest.approx(1.3 * 0.010, abs=1e-12)  # v times the 10 ms more
    assert dec.on_closest(msg, msg.stamp_ns + 11 * MS)[0].d_max == pytest.approx(late)


# --- policy off: no avoidance, measuring only -------------------------------------


def joint_state(robot="ur5", cycle=0, cell="two_arm"):
    from protocol.messages import JointState

    return JointState(cell=cell, robot=robot, cycle=cycle, stamp_ns=T0 + cycle * 4 * MS, received_ns=T0 + cycle * 4 * MS + MS,
                      positions=(0.0,) * 6, velocities=(0.0,) * 6, override=1.0, state="RUN")


def test_policy_off_answers_every_joint_state_with_full_speed_and_decides_nothing_else(cell):
    dec = Decider(cell, "off", "linear")
    assert (dec.policy, dec.law, dec.coordinator) == ("off", "none", None)
    p = cell.policy
    for cycle in range(3):
        for robot in dec.robots:
            now = T0 + cycle * 4 * MS + LAT
            (o,) = dec.on_joints(joint_state(robot, cycle), now)
            assert o == Override(cell="two_arm", robot=robot, cycle=cycle, stamp_ns=now, value=1.0, hold=False, policy="off",
                                 law="none", distance=p.d_max, d_min=p.d_min, d_max=p.d_max, approaching=False, reason="clear")
    # no deadline, no Closest, no resume: a run without avoidance is never held by the decider
    assert dec.tick(T0 + 10**10) == [] and dec.on_closest(closest(0.0, 1.0), T0 + 10**10) == []
    assert dec.resume("ur5", T0 + 10**10) == [] and not dec.state("ur5").hold
    with pytest.raises(ValueError, match="no robot"):
        dec.on_joints(joint_state("ur3"), T0)
    with pytest.raises(ValueError, match="cell"):
        dec.on_joints(joint_state(cell="elsewhere"), T0)


def test_joint_states_decide_nothing_under_a_real_policy(cell):
    dec = Decider(cell, "constant")
    assert dec.on_joints(joint_state(), T0) == []
    with pytest.raises(ValueError, match="unknown policy"):
        Decider(cell, "none")


def test_the_start_up_hold_state_for_replay_is_what_the_deadline_leaves(cell):
    """held_before_start puts a robot where the start-up deadline HOLD puts it: the next good Closest releases it to
    the restart value, as after a real deadline HOLD; a robot already decided on refuses it; rewind undoes a step."""
    live = Decider(cell, start_ns=T0)
    assert [o.robot for o in live.tick(T0 + live.deadline_ns + 1)] == ["ur5", "ur10"]  # nothing heard: both held
    c = closest(1.0, cycle=1)
    want = live.on_closest(c, T0 + live.deadline_ns + 2 * MS)[0]
    dec = Decider(cell, start_ns=T0)
    snap = dec.snapshot("ur5")
    fresh = dec.on_closest(c, T0 + dec.deadline_ns + 2 * MS)[0]
    assert fresh.value != want.value  # a decider that never held it goes on from its start value
    with pytest.raises(ValueError, match="decided on"):
        dec.held_before_start("ur5")
    dec.rewind(snap)
    dec.held_before_start("ur5")
    assert dec.state("ur5").hold and dec.state("ur5").reason == "deadline"
    assert encode(dec.on_closest(c, T0 + dec.deadline_ns + 2 * MS)[0]) == encode(want)

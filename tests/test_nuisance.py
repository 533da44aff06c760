"""The run summary counts nuisance holds: holds for late or missing data that began with nothing near (the last
distance decided on beyond its d_max), the holds a decision on a proven bound would spare."""

from __future__ import annotations

from conftest import TWO_ARM, cell_of
from factories import override
from services.launcher.core import RunLog

MS = 1_000_000


def ov(cycle, reason, distance, hold=False):
    return override("ur5", cycle, 0.0 if hold else 1.0, hold, stamp_ns=cycle * 10 * MS, distance=distance, reason=reason)


def test_a_hold_for_late_data_with_nothing_near_is_a_nuisance_and_one_near_something_is_not():
    log = RunLog(cell_of(TWO_ARM))
    feed = [ov(1, "clear", 0.60), ov(2, "deadline", 0.60, hold=True), ov(3, "deadline", 0.60, hold=True),  # one hold, a nuisance
            ov(4, "clear", 0.60),
            ov(5, "warning", 0.30), ov(6, "incomplete", 0.0, hold=True),  # near the block: not a nuisance
            ov(7, "warning", 0.30), ov(8, "hold", 0.01, hold=True)]  # a distance hold: never a nuisance
    for m in feed:
        log.on_override(m)
    r = log.robots["ur5"]
    assert r.holds == 3 and r.nuisance_holds == 1
    s = log.summary("constant", True, {}, {})
    assert s["robots"]["ur5"]["nuisance_holds"] == 1 and s["robots"]["ur10"]["nuisance_holds"] == 0

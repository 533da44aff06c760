"""One decider speaks: the gateway follows one decider instance, holds every robot while a second one speaks, and
follows a new one only after the one it followed went silent (a decider restarted)."""

from __future__ import annotations

import time

from conftest import TWO_ARM, wait_for
from protocol import keys
from protocol.errors import ProtocolError
from protocol.messages import ControllerCommand, Override, decode
from services.common.cell import load_cell
from services.gateway.core import FOLLOW_NS
from test_distributed import cell_copy, start_pipeline
from test_gateway import PERIOD, Harness, key, override


def test_overrides_from_a_second_decider_hold_every_robot_until_it_is_silent():
    h = Harness(load_cell(TWO_ARM))
    h.connect()
    h.cycle()
    ok = lambda c, who="A": [(key(r), override(r, c, value=0.8, decider=who)) for r in ("ur5", "ur10")]  # noqa: E731
    h.cycle(ok(0))
    h.cycle(ok(1))
    assert h.gw.decider == "A" and all(not c.hold for c in h.commands[-2:])
    # B speaks for ur5 only, once, with a fresh cycle: both robots are held
    h.cycle(ok(2) + [(key("ur5"), override("ur5", 2, value=1.0, decider="B"))])
    assert h.gw.rejected["decider"] == 1 and h.gw.rival == "B"
    held = h.commands[-2:]
    assert {c.robot for c in held} == {"ur5", "ur10"} and all(c.hold and c.reason == "two deciders" for c in held)
    # A keeps deciding: still held, for as long as B was heard within FOLLOW_NS
    n = FOLLOW_NS // PERIOD
    for c in range(3, 3 + n - 2):
        h.cycle(ok(c))
    assert all(c.hold for c in h.commands[-2:]) and h.commands[-1].reason == "two deciders"
    for c in range(3 + n - 2, 3 + n + 3):
        h.cycle(ok(c))
    last = {c.robot: c for c in h.commands}
    assert all(not last[r].hold and last[r].reason == "override" for r in ("ur5", "ur10")), last
    assert h.gw.decider == "A"


def test_a_restarted_decider_is_followed_once_the_first_is_silent():
    h = Harness(load_cell(TWO_ARM))
    h.connect()
    h.cycle()
    h.cycle([(key("ur5"), override("ur5", 0, value=0.5, decider="host-1"))])
    for _ in range(FOLLOW_NS // PERIOD + 2):  # host-1 gone: the gateway holds at its deadline meanwhile
        h.cycle()
    c0 = h.gw.cycle
    h.cycle([(key("ur5"), override("ur5", c0, value=0.5, decider="host-2"))])
    assert h.gw.decider == "host-2" and h.gw.rejected["decider"] == 0
    assert not h.commands[-1].hold and h.commands[-1].reason == "override"


def test_a_second_decider_process_holds_the_cell_and_the_gateway_says_so(spawn, router, zsession, tmp_path):
    import yaml

    cell_path = cell_copy(tmp_path, TWO_ARM)
    d = yaml.safe_load(cell_path.read_text())
    for r in d["robots"]:
        r["program"]["loop"] = True
    cell_path.write_text(yaml.safe_dump(d))
    cell = load_cell(cell_path)
    commands: list[ControllerCommand] = []
    overrides: list[Override] = []

    def keep(cls, into):
        def cb(s):
            try:
                into.append(decode(s.payload.to_bytes(), cls))
            except ProtocolError:
                pass
        return cb

    subs = [zsession.declare_subscriber(keys.all_commands(cell.name), keep(ControllerCommand, commands)),
            zsession.declare_subscriber(keys.all_overrides(cell.name), keep(Override, overrides))]

    try:
        a = spawn(["decider", cell_path, "--connect", router], name="decider-a")
        a.wait_ready()
        start_pipeline(spawn, router, cell_path, ("ur5", "ur10"))
        wait_for(lambda: any(not c.hold for c in commands if c.robot == "ur10"), "ur10 released by decider A")
        followed = {o.decider for o in overrides}
        assert len(followed) == 1 and "" not in followed, followed
        b = spawn(["decider", cell_path, "--connect", router], name="decider-b")
        b.wait_ready()
        wait_for(lambda: len({o.decider for o in overrides}) == 2, "overrides from decider B")
        time.sleep(0.5)  # what was in flight when B's first override came
        t_both = time.time_ns()
        time.sleep(1.5)
        # while both speak, every robot is held (told HOLD now, or already) and nothing lets one move
        last = {c.robot: c for c in commands}
        assert all(last[r].hold for r in ("ur5", "ur10")), last
        assert not [c for c in commands if c.stamp_ns > t_both and not c.hold]
        assert "two deciders" in (tmp_path / "gateway.log").read_text()
        assert b.stop() == 0
        t_gone = time.time_ns()
        wait_for(lambda: any(not c.hold for c in commands if c.stamp_ns > t_gone), "a robot released once decider B is gone")
    finally:
        for s in subs:
            s.undeclare()
    log = (tmp_path / "gateway.log").read_text()
    assert "two deciders" in log and "gateway follows decider" in log, log[-3000:]

"""The shipped programs: at full speed without avoidance they collide; each robot's own path is clear."""

import numpy as np
import pytest

from conftest import PANEL, TWO_ARM
from services.common.cell import load_cell
from services.common.engine import Scene
from services.common.program import Trajectory, motion_pose, motion_velocity, trajectory


def timeline_min(scene, moving_robots, move_obstacles=True, step=0.02):
    cell = scene.cell
    trajs = {r.id: trajectory(r) for r in cell.robots}
    span = max(t.duration for t in trajs.values())
    worst = {r: (np.inf, None) for r in moving_robots}
    for tau in np.arange(0.0, span + 1e-9, step):
        for r in cell.robots:
            scene.set_robot(r.id, trajs[r.id].position(tau if r.id in moving_robots else 0.0))
        for o in cell.obstacles:
            if o.motion:
                scene.set_obstacle(o.id, motion_pose(o.motion, tau if move_obstacles else 0.0))
        for rid in moving_robots:
            res = scene.query(rid)
            if res.distance < worst[rid][0]:
                worst[rid] = (res.distance, res.other)
    return worst


@pytest.mark.parametrize("path", [TWO_ARM, PANEL])
def test_full_speed_without_avoidance_makes_contact(path):
    scene = Scene(load_cell(path))
    worst = timeline_min(scene, [r.id for r in scene.cell.robots])
    assert min(d for d, _ in worst.values()) == 0.0


@pytest.mark.parametrize("path", [TWO_ARM, PANEL])
def test_each_path_alone_stays_clear(path):
    """With the others parked (and the clamp open) every path keeps well above d_min: contact comes from timing,
    so a robot that waits can still finish its program."""
    scene = Scene(load_cell(path))
    for r in scene.cell.robots:
        d, other = timeline_min(scene, [r.id], move_obstacles=False)[r.id]
        assert d > scene.cell.policy.d_min + 0.05, (r.id, d, other)


def test_trajectory_time_scaling_and_endpoints():
    cell = load_cell(TWO_ARM)
    tr = trajectory(cell.robot("ur5"))
    wps = cell.robot("ur5").program.waypoints
    assert tr.duration == pytest.approx(wps[-1].t)
    assert np.allclose(tr.position(0.0), wps[0].q) and np.allclose(tr.position(wps[1].t), wps[1].q)
    assert np.allclose(tr.velocity(0.0), 0) and np.allclose(tr.velocity(wps[1].t), 0)
    h = 1e-6
    tau = 1.3
    assert np.allclose(tr.velocity(tau), (tr.position(tau + h) - tr.position(tau - h)) / (2 * h), atol=1e-6)
    assert tr.finished(tr.duration) and not tr.finished(tr.duration - 0.1)
    assert np.allclose(tr.position(tr.duration + 5), wps[-1].q)


def test_speed_waypoints_and_loop():
    from services.common.cell import Program, Waypoint

    prog = Program((Waypoint((0.0, 0.0)), Waypoint((1.0, 0.5), speed=1.0)), loop=True)
    tr = Trajectory(prog)
    # peak joint speed of the smoothstep move equals the limit
    peak = max(np.abs(tr.velocity(t)).max() for t in np.linspace(0, 1.5, 301))
    assert peak == pytest.approx(1.0, rel=1e-3)
    assert tr.duration == pytest.approx(3.0) and not tr.finished(100.0)
    assert np.allclose(tr.position(tr.duration), [0.0, 0.0])


def test_obstacle_motion_interpolates():
    clamp = load_cell(PANEL).obstacle("clamp")
    m = clamp.motion
    assert np.allclose(motion_pose(m, 0.0)[:3, 3], m.points[0].pose[:3, 3])
    assert np.allclose(motion_pose(m, 3.5)[:3, 3], m.points[3].pose[:3, 3])
    h = 1e-6
    v = motion_velocity(m, 2.5)
    fd = (motion_pose(m, 2.5 + h)[:3, 3] - motion_pose(m, 2.5 - h)[:3, 3]) / (2 * h)
    assert np.allclose(v, fd, atol=1e-6) and v[2] < 0

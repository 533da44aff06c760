"""Message factories for the tests: a valid Closest or Override of the two_arm cell, any field given by name."""

from __future__ import annotations

from protocol.messages import Closest, Override

CELL = "two_arm"


def closest(d: float, speed: float = 0.0, *, cycle: int = 0, stamp_ns: int = 0, robot: str = "ur5", other_speed: float = 0.0,
            link_speed: float | None = None, cell: str = CELL, **fields) -> Closest:
    """A Closest along x: this robot's witness point at the origin, the other's at (d, 0, 0).

    speed: this robot's point velocity along +x (toward the other: positive = its link approaches);
    other_speed: the other point's velocity along -x (positive = it approaches); ``fields`` replace any others.
    """
    f = dict(cell=cell, robot=robot, cycle=cycle, stamp_ns=stamp_ns, distance=d, link="forearm_link", other="ur10:forearm_link",
             point=(0.0, 0.0, 0.0), other_point=(d, 0.0, 0.0), point_velocity=(speed, 0.0, 0.0),
             other_velocity=(0.0 - other_speed, 0.0, 0.0), approach_speed=speed + other_speed,
             link_speed=abs(speed) if link_speed is None else link_speed, link_accel=0.0, link_jerk=0.0, complete=True)
    f.update(fields)
    return Closest(**f)


def override(robot: str = "ur5", cycle: int = 0, value: float = 1.0, hold: bool = False, *, stamp_ns: int = 1, cell: str = CELL,
             **fields) -> Override:
    """A constant-policy Override, "hold" when ``hold`` else "clear"; ``fields`` replace any others."""
    f = dict(cell=cell, robot=robot, cycle=cycle, stamp_ns=stamp_ns, value=value, hold=hold, policy="constant", law="linear",
             distance=0.5, d_min=0.02, d_max=0.45, approaching=False, reason="hold" if hold else "clear")
    f.update(fields)
    return Override(**f)

"""Joint-space programs: waypoint lists as a trajectory q(tau) over nominal program time tau."""

from __future__ import annotations

import numpy as np

from services.common.cell import Program, RobotSpec


class Trajectory:
    """Point-to-point moves between waypoints, each a smoothstep in time (zero speed at waypoints).

    ``tau`` is the program's nominal time at 100 % override; a controller scales how fast tau
    advances, so positions follow the same path whatever the override.
    """

    def __init__(self, program: Program, joint_speeds: list[float] | None = None):
        wps = program.waypoints
        self.loop = program.loop
        self.points = np.array([w.q for w in wps], dtype=float)
        times = [0.0]
        for k in range(1, len(wps)):
            w = wps[k]
            if w.t is not None:
                dt = w.t - times[-1]
                if dt <= 0:
                    raise ValueError(f"waypoint {k}: arrival time {w.t} is not after {times[-1]}")
            else:
                # smoothstep peaks at 1.5x the mean speed: size the move so the peak is the limit.
                delta = np.abs(self.points[k] - self.points[k - 1])
                dt = max(1.5 * float(delta.max()) / w.speed, 1e-3)
            times.append(times[-1] + dt)
        if self.loop and len(wps) > 1:
            delta = np.abs(self.points[0] - self.points[-1])
            if delta.max() > 0:
                speed = wps[1].speed or 1.0
                times_back = 1.5 * float(delta.max()) / speed if wps[1].t is None else (wps[1].t - 0.0)
                self.points = np.vstack([self.points, self.points[:1]])
                times.append(times[-1] + max(times_back, 1e-3))
        self.times = np.array(times)
        self.duration = float(self.times[-1])

    def _locate(self, tau: float) -> tuple[int, float, float]:
        if self.duration <= 0:
            return 0, 0.0, 1.0
        if self.loop:
            tau = tau % self.duration
        tau = min(max(tau, 0.0), self.duration)
        k = int(np.searchsorted(self.times, tau, side="right")) - 1
        k = min(max(k, 0), len(self.times) - 2)
        seg = self.times[k + 1] - self.times[k]
        return k, (tau - self.times[k]) / seg, seg

    def position(self, tau: float) -> np.ndarray:
        if len(self.points) == 1:
            return self.points[0].copy()
        k, u, _ = self._locate(tau)
        h = u * u * (3.0 - 2.0 * u)
        return self.points[k] + (self.points[k + 1] - self.points[k]) * h

    def velocity(self, tau: float) -> np.ndarray:
        """dq/dtau (joint velocity at 100 % override)."""
        if len(self.points) == 1:
            return np.zeros(self.points.shape[1])
        k, u, seg = self._locate(tau)
        dh = 6.0 * u * (1.0 - u) / seg
        return (self.points[k + 1] - self.points[k]) * dh

    def finished(self, tau: float) -> bool:
        return not self.loop and tau >= self.duration


def trajectory(robot: RobotSpec) -> Trajectory:
    return Trajectory(robot.program, [j.velocity for j in robot.joints])


def motion_pose(motion, t: float) -> np.ndarray:
    """Pose of a scripted obstacle at run time t: smoothstep in position between points, orientation of the nearer point."""
    pts = motion.points
    span = pts[-1].t
    if motion.loop and span > 0:
        t = t % span
    if t <= pts[0].t:
        return pts[0].pose.copy()
    if t >= span:
        return pts[-1].pose.copy()
    k = max(i for i, p in enumerate(pts) if p.t <= t)
    a, b = pts[k], pts[k + 1]
    u = (t - a.t) / (b.t - a.t)
    h = u * u * (3.0 - 2.0 * u)
    out = (a if u < 0.5 else b).pose.copy()
    out[:3, 3] = a.pose[:3, 3] + (b.pose[:3, 3] - a.pose[:3, 3]) * h
    return out


def motion_velocity(motion, t: float) -> np.ndarray:
    """Linear velocity (m/s) of a scripted obstacle at run time t."""
    pts = motion.points
    span = pts[-1].t
    if motion.loop and span > 0:
        t = t % span
    if t <= pts[0].t or t >= span:
        return np.zeros(3)
    k = max(i for i, p in enumerate(pts) if p.t <= t)
    a, b = pts[k], pts[k + 1]
    u = (t - a.t) / (b.t - a.t)
    return (b.pose[:3, 3] - a.pose[:3, 3]) * 6.0 * u * (1.0 - u) / (b.t - a.t)

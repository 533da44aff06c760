"""Pure controller simulation: robot programs under a speed override, HOLD braking, ASCII request handling."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from protocol import ascii as A
from protocol.messages import ObstaclePose, SimTruth, TruthTick
from services.common.cell import Cell, RobotSpec
from services.common.program import Trajectory, motion_pose, motion_velocity, trajectory

# Below this nominal tool speed (m per s of program time) the tool point is taken as still,
# so HOLD stops at once instead of dividing by ~0.
V_EPS = 1e-4
# v_nom depends on tau alone, so it is kept on a grid of this step (s of program time) and
# interpolated: braking then costs about one FK per tick instead of six (the tick must keep up
# on a loaded 2-core host); linear interpolation of the smooth v_nom is off by ~1e-6 m/s on the UR10.
V_GRID = 0.002
V_GRID_MAX = 100_000  # cached grid points before the cache starts over (long looping programs)

TcpSpeed = Callable[[np.ndarray, np.ndarray], float]


def tcp_speed_function(spec: RobotSpec) -> TcpSpeed:
    """|d p_tcp / d tau| from joints q and dq/dtau: the tool origin, or the last link without a tool."""
    from services.common.robot import TOOL_LINK, RobotModel

    model = RobotModel(spec)
    q0 = np.asarray(spec.program.waypoints[0].q, dtype=float)
    # fk() returns links in chain order with the tool last, so the last key is the TCP frame.
    link = TOOL_LINK if spec.tool else list(model.fk(q0))[-1]

    def speed(q: np.ndarray, dq: np.ndarray) -> float:
        point = model.fk(q)[link][:3, 3]
        return float(np.linalg.norm(model.point_velocity(q, dq, link, point)))

    return speed


class RobotSim:
    """One robot: path parameter tau (program time at 100 %), applied speed scale s, target and HOLD."""

    def __init__(self, spec: RobotSpec, traj: Trajectory, tcp_speed: TcpSpeed, ramp: float, held: bool = False):
        self.id = spec.id
        self.spec = spec
        self.traj = traj
        self.tcp_speed = tcp_speed
        self.ramp = ramp
        self.decel = spec.brake_decel
        self.tau = 0.0
        self.target = 1.0
        self.hold = held
        self.s = 0.0 if held else 1.0
        self.distance: A.DistanceNotice | None = None
        self._v_grid: dict[int, float] = {}
        self._q = traj.position(0.0)
        self._qd = np.zeros_like(self._q)

    @property
    def done(self) -> bool:
        return self.traj.finished(self.tau)

    @property
    def state(self) -> str:
        if self.done:
            return A.DONE
        if self.hold:
            return A.STOPPING if self.s > 0.0 else A.HOLD
        return A.RUN

    @property
    def positions(self) -> np.ndarray:
        return self._q

    @property
    def velocities(self) -> np.ndarray:
        return self._qd

    def nominal_tcp_speed(self, tau: float | None = None) -> float:
        """v_nom(tau) = |d p_tcp / d tau|, interpolated on the V_GRID grid."""
        x = (self.tau if tau is None else tau) / V_GRID
        k = math.floor(x)
        f = x - k
        return (1.0 - f) * self._v_at(k) + f * self._v_at(k + 1)

    def _v_at(self, k: int) -> float:
        v = self._v_grid.get(k)
        if v is None:
            if len(self._v_grid) >= V_GRID_MAX:
                self._v_grid.clear()
            tau = k * V_GRID
            v = self._v_grid[k] = self.tcp_speed(self.traj.position(tau), self.traj.velocity(tau))
        return v

    def step(self, dt: float) -> None:
        if self.done:
            self._qd = np.zeros_like(self._q)
            return
        s0 = self.s
        if self.hold:
            s1 = self._brake(s0, dt)
        else:
            step = self.ramp * dt
            s1 = min(s0 + step, self.target) if s0 < self.target else max(s0 - step, self.target)
        self.s = s1
        # Trapezoid in s: tau is continuous and positions never jump, whatever the override does.
        self.tau += dt * 0.5 * (s0 + s1)
        if self.traj.finished(self.tau):
            self.tau = self.traj.duration
            self._q = self.traj.position(self.tau)
            self._qd = np.zeros_like(self._q)
            return
        self._q = self.traj.position(self.tau)
        self._qd = self.traj.velocity(self.tau) * s1

    def _brake(self, s0: float, dt: float) -> float:
        """Next s so that the tool speed s * v_nom(tau) drops by brake_decel * dt this tick."""
        v_nom = self.nominal_tcp_speed() if s0 > 0.0 else 0.0
        if v_nom < V_EPS:
            return 0.0
        v_next = max(s0 * v_nom - self.decel * dt, 0.0)
        s1 = v_next / v_nom
        # v_nom at the end of the tick, not at its start: the arm's own speed-up along the path
        # would otherwise eat into the deceleration (10 % longer stops seen on the UR10).
        for _ in range(2):
            v1 = self.nominal_tcp_speed(self.tau + dt * 0.5 * (s0 + s1))
            if v1 < V_EPS:
                return 0.0
            s1 = v_next / v1
        # Never faster during a stop, even where the path itself slows the tool down.
        return min(s1, s0)

    def joints(self) -> A.RobotJoints:
        return A.RobotJoints(
            self.id,
            self.state,
            min(max(100.0 * self.s, 0.0), 100.0),
            tuple(self._q.tolist()),
            tuple(self._qd.tolist()),
        )


class ControllerSim:
    """Every robot of a cell at a fixed tick; answers ASCII requests. Time comes in as arguments."""

    def __init__(
        self,
        cell: Cell,
        *,
        tick_hz: float = 500.0,
        ramp: float = 4.0,
        start_ns: int = 0,
        start_held: bool = False,
        tcp_speed: dict[str, TcpSpeed] | None = None,
    ):
        if not tick_hz > 0:
            raise ValueError(f"tick rate must be > 0, got {tick_hz}")
        if not ramp > 0:
            raise ValueError(f"override ramp must be > 0 per second, got {ramp}")
        self.cell = cell
        self.tick_ns = max(int(round(1e9 / tick_hz)), 1)
        self.dt = self.tick_ns / 1e9
        self.start_ns = start_ns
        self.motion_start_ns: int | None = None  # when the first robot ran
        self.time_ns = start_ns  # controller clock at the latest tick
        self.tick = 0
        self.robots: dict[str, RobotSim] = {}
        for spec in cell.robots:
            speed = (tcp_speed or {}).get(spec.id) or tcp_speed_function(spec)
            self.robots[spec.id] = RobotSim(spec, trajectory(spec), speed, ramp, start_held)
        self.dynamic = [o for o in cell.obstacles if o.motion is not None]
        self._jpos_tick = -1
        self._jpos_body = b""

    # --- time ------------------------------------------------------------------

    @property
    def next_tick_ns(self) -> int:
        return self.time_ns + self.tick_ns

    def due(self, now_ns: int) -> bool:
        return now_ns >= self.time_ns + self.tick_ns

    def step(self) -> None:
        for r in self.robots.values():
            r.step(self.dt)
        self.tick += 1
        self.time_ns += self.tick_ns
        if self.motion_start_ns is None and any(r.state == "RUN" for r in self.robots.values()):
            # the scripted obstacles start with the programs, so the cell's timeline holds at 100 %
            self.motion_start_ns = self.time_ns

    def resync(self, now_ns: int) -> None:
        """Skip ticks the process could not run (it was stalled): the robots wait, they never jump."""
        self.time_ns = max(self.time_ns, now_ns - self.tick_ns)

    # --- requests --------------------------------------------------------------

    def handle_line(self, line: bytes | A.AsciiError) -> tuple[bytes, bool]:
        """One request line (or the framing error for it) -> (reply line, whether it was valid)."""
        if isinstance(line, A.AsciiError):
            return self._error(line), False
        try:
            req = A.parse_request(line)
        except A.AsciiError as e:
            return self._error(e), False
        if isinstance(req, A.JointRequest):
            return self._jpos(req.seq), True
        reply = self.handle(req)
        return A.encode_reply(reply), not isinstance(reply, A.ErrorReply)

    def handle(self, req: A.Request) -> A.Reply:
        """Apply one parsed request; always returns exactly one reply."""
        if isinstance(req, A.JointRequest):
            return self.joint_reply(req.seq)
        if isinstance(req, A.Ping):
            return A.Ack(req.seq, req.VERB)
        r = self.robots.get(req.robot)
        if r is None:
            return A.ErrorReply(req.seq, A.UNKNOWN_ROBOT, f"no robot {req.robot!r} in cell {self.cell.name}")
        if isinstance(req, A.OverrideCommand):
            r.target = req.percent / 100.0
            return A.Ack(req.seq, req.VERB, _fmt_percent(req.percent))
        if isinstance(req, A.HoldCommand):
            if not r.done:
                r.hold = True
            return A.Ack(req.seq, req.VERB, r.state)
        if isinstance(req, A.ResumeCommand):
            r.hold = False
            return A.Ack(req.seq, req.VERB, r.state)
        if isinstance(req, A.DistanceNotice):
            r.distance = req
            return A.Ack(req.seq, req.VERB)
        return A.ErrorReply(req.seq, A.INTERNAL, f"unhandled request {type(req).__name__}")

    def joint_reply(self, seq: int) -> A.JointReply:
        return A.JointReply(seq, self.time_ns, tuple(r.joints() for r in self.robots.values()))

    def _jpos(self, seq: int) -> bytes:
        # Encode the robots once per tick; a flood of JPOS? then costs a splice per request.
        if self._jpos_tick != self.tick:
            self._jpos_body = A.encode_reply(self.joint_reply(0))[len(b"JPOS 0 "):]
            self._jpos_tick = self.tick
        out = b"JPOS %d " % seq + self._jpos_body
        if len(out) > A.MAX_LINE:
            return A.encode_reply(self.joint_reply(seq))
        return out

    @staticmethod
    def _error(e: A.AsciiError) -> bytes:
        code = e.code if e.code in A.CODES else A.BADLINE
        return A.encode_reply(A.ErrorReply(e.seq, code, str(e) or "invalid line"))

    # --- Zenoh outputs ---------------------------------------------------------

    def truth_tick(self) -> TruthTick:
        """The ground truth of the tick just stepped (several go into one SimTruth: see ``truth``)."""
        return TruthTick(
            tick=self.tick,
            stamp_ns=self.time_ns,
            robots={rid: tuple(r.positions.tolist()) for rid, r in self.robots.items()},
            obstacles=self._scripted_at(self.motion_time(self.time_ns)),
        )

    def truth(self, ticks) -> SimTruth:
        return SimTruth(cell=self.cell.name, ticks=tuple(ticks))

    def _scripted_at(self, t: float) -> dict[str, tuple[float, ...]]:
        out = {}
        for o in self.dynamic:
            m = motion_pose(o.motion, t)
            out[o.id] = tuple(float(x) for x in m[:3, 3]) + matrix_quat(m[:3, :3])
        return out

    def motion_time(self, now_ns: int) -> float:
        """Seconds of the scripted obstacles' timeline: wall time since the first robot ran (they ignore the override)."""
        return 0.0 if self.motion_start_ns is None else max(now_ns - self.motion_start_ns, 0) / 1e9

    def obstacle_poses(self, now_ns: int) -> list[ObstaclePose]:
        """Poses of the scripted dynamic obstacles at wall time now (they ignore the override)."""
        t = self.motion_time(now_ns)
        out = []
        for o in self.dynamic:
            m = motion_pose(o.motion, t)
            out.append(
                ObstaclePose(
                    cell=self.cell.name,
                    obstacle=o.id,
                    stamp_ns=now_ns,
                    position=tuple(float(x) for x in m[:3, 3]),
                    orientation=matrix_quat(m[:3, :3]),
                    velocity=tuple(float(x) for x in motion_velocity(o.motion, t)),
                )
            )
        return out


def _fmt_percent(p: float) -> str:
    return f"{p:.6g}"


def matrix_quat(R) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a rotation matrix (Shepperd: branch on the largest component)."""
    m = np.asarray(R, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s)
    n = math.sqrt(sum(x * x for x in q))
    x, y, z, w = (float(v / n) for v in q)
    if w < 0.0:
        x, y, z, w = -x, -y, -z, -w
    return (x, y, z, w)

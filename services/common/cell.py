"""Cell descriptions: load and validate a cell YAML file into plain data (no FCL, no meshes loaded)."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from protocol.keys import check_id
from protocol.errors import ProtocolError
from protocol.messages import LAWS, POLICIES
from services.common.urdf import PACKAGE_PREFIX, JointSpec, resolve_package, urdf_summary


class CellError(ValueError):
    """A cell file that cannot be used; the message names the file, the path inside it and the problem."""


@dataclass(frozen=True)
class Waypoint:
    q: tuple[float, ...]
    t: float | None = None  # absolute time of arrival, s
    speed: float | None = None  # max joint speed on the segment into this waypoint, rad/s


@dataclass(frozen=True)
class Program:
    waypoints: tuple[Waypoint, ...]
    loop: bool = False


@dataclass(frozen=True)
class ToolSpec:
    mesh: str  # absolute path
    link: str
    pose: np.ndarray  # 4x4 tool2flange


@dataclass(frozen=True)
class RobotSpec:
    id: str
    urdf: str  # absolute path
    base: np.ndarray  # 4x4 base2cell
    geometry: str  # "collision" | "visual"
    joints: tuple[JointSpec, ...]
    links: tuple[str, ...]  # links with geometry (tool excluded), in URDF order
    tool: ToolSpec | None
    brake_decel: float  # m/s^2, braking deceleration capability
    brake_jerk: float  # m/s^3
    program: Program
    self_check: bool = True  # distances between the robot's own links (see RobotModel.self_pairs)
    self_allowed: tuple[tuple[str, str], ...] = ()  # own link pairs never checked (like MoveIt's disabled collisions)
    priority: int | None = None  # who goes first where paths meet: lower first; None: the robot's place in the cell

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def limits(self) -> list[list[float]]:
        return [[j.lower, j.upper] for j in self.joints]

    @property
    def all_links(self) -> tuple[str, ...]:
        """Links with geometry plus the tool, as the distance engine names them."""
        return self.links + (("tool",) if self.tool else ())


@dataclass(frozen=True)
class MotionPoint:
    pose: np.ndarray  # 4x4 obstacle2cell
    t: float  # s since the start of the run


@dataclass(frozen=True)
class Motion:
    """A scripted path of a dynamic obstacle (a clamp, a slide) that the simulator plays."""

    points: tuple[MotionPoint, ...]
    loop: bool = False


@dataclass(frozen=True)
class ObstacleSpec:
    id: str
    shape: str  # box | cylinder | sphere | mesh
    size: tuple[float, ...]  # box [x,y,z] full extents, cylinder [r, length], sphere [r]; mesh: scale [s]
    mesh: str | None
    pose: np.ndarray  # 4x4 obstacle2cell (a dynamic obstacle's initial pose)
    dynamic: bool
    motion: Motion | None = None


@dataclass(frozen=True)
class PolicySpec:
    kind: str = "constant"  # one of protocol.messages.POLICIES
    law: str = "rate_independent"  # one of protocol.messages.LAWS
    d_min: float = 0.02
    d_max: float = 0.45
    d_bar: float = 0.3
    recovery: float = 1.1  # per t_ref step, when receding
    t_ref: float = 0.046
    reaction_time: float = 0.02
    cushion: float = 0.02
    hysteresis: float = 0.02
    auto_resume: bool = True
    deadline_s: float = 0.02  # no Closest for this long (and no motion bound): HOLD
    late_deadline_s: float = 0.05  # with a motion bound, late data is decided on it until its good data is this old
    # A robot's own links against each other: hold at self_d_min, slow inside self_d_max. A
    # robot's links pass each other closely by design (a wrist folds within centimetres of its
    # forearm), so the zone for self-collision is far smaller than the one for other objects.
    self_d_min: float = 0.005
    self_d_max: float = 0.012
    self_slow_time: float = 0.25  # s the controller takes to bring the override down (see Decider.self_zone)
    # ms a worker's query may take per cycle (FK included) before it stops on a proven lower bound
    # (exact: false); None: BUDGET_SHARE of the cycle period (see query_budget_ns)
    budget_ms: float | None = None
    # m/s^2: the fastest any point of a robot speeds up, for the decider's bound on late data (industrial arms reach
    # 10-15 m/s^2 at the tool; the shipped programs' smoothstep moves up to about 10)
    late_accel: float = 20.0


SELF_HORIZON = 0.1  # m: own-link pairs farther than this are proven so, not measured
BUDGET_SHARE = 0.4  # default query budget: this share of the cycle period (4 ms at 100 Hz, 1.6 ms at 250 Hz)


def query_budget_ns(cell: "Cell") -> int:
    """A worker's time budget per query and cycle, ns: policy.budget_ms, else BUDGET_SHARE of the period."""
    ms = cell.policy.budget_ms
    if ms is None:
        return int(BUDGET_SHARE * 1e9 / cell.rate_hz)
    return int(ms * 1e6)


def self_horizon(policy: PolicySpec) -> float:
    """How far the engine measures pairs of a robot's own links: beyond, it only proves them farther. Far beyond
    the self zone, so the decider sees the pair it acts on, and its approach, before the zone."""
    return max(SELF_HORIZON, 5.0 * policy.self_d_max)


@dataclass(frozen=True)
class ShardSpec:
    count: int
    links: tuple[tuple[str, ...], ...] | None  # explicit link lists per shard, or None for the default split


@dataclass(frozen=True)
class Cell:
    name: str
    path: str
    rate_hz: float
    max_pose_age_s: float
    robots: tuple[RobotSpec, ...]
    obstacles: tuple[ObstacleSpec, ...]
    policy: PolicySpec
    sharding: dict[str, ShardSpec] = field(default_factory=dict)
    source: str = ""  # the YAML text it was loaded from

    def robot(self, rid: str) -> RobotSpec:
        for r in self.robots:
            if r.id == rid:
                return r
        raise KeyError(f"cell {self.name!r} has no robot {rid!r}")

    def obstacle(self, oid: str) -> ObstacleSpec:
        for o in self.obstacles:
            if o.id == oid:
                return o
        raise KeyError(f"cell {self.name!r} has no obstacle {oid!r}")

    def shards(self, rid: str) -> ShardSpec:
        return self.sharding.get(rid, ShardSpec(1, None))


def pose_matrix(xyz=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0)) -> np.ndarray:
    """4x4 from translation and fixed-axis roll-pitch-yaw (URDF convention: R = Rz(y) Ry(p) Rx(r))."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    m = np.eye(4)
    m[:3, :3] = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    m[:3, 3] = xyz
    return m


def quat_matrix(xyz, quat) -> np.ndarray:
    """4x4 from translation and unit quaternion (x, y, z, w)."""
    x, y, z, w = quat
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {tuple(quat)} has no direction")
    x, y, z, w = x / n, y / n, z / n, w / n
    m = np.eye(4)
    m[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    m[:3, 3] = xyz
    return m


class _Doc:
    """Walks a YAML document keeping the path, so every error says where it is."""

    def __init__(self, file: str):
        self.filename = file

    def fail(self, path: str, problem: str):
        raise CellError(f"{self.filename}: {path or '<document>'}: {problem}")

    def mapping(self, v: Any, path: str, required: set[str], optional: set[str]) -> dict:
        if not isinstance(v, dict):
            self.fail(path, f"expected a mapping, got {_kind(v)}")
        for k in v:
            if not isinstance(k, str):
                self.fail(path, f"key {k!r} is not a string")
            if k not in required and k not in optional:
                allowed = ", ".join(sorted(required | optional))
                self.fail(_join(path, k), f"unknown key (allowed: {allowed})")
        for k in sorted(required):
            if k not in v:
                self.fail(_join(path, k), "missing required key")
        return v

    def number(self, v: Any, path: str, lo: float | None = None, hi: float | None = None, positive=False) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.fail(path, f"expected a number, got {_kind(v)}")
        x = float(v)
        if not math.isfinite(x):
            self.fail(path, f"{x} is not a finite number")
        if positive and x <= 0:
            self.fail(path, f"{x} must be > 0")
        if lo is not None and x < lo:
            self.fail(path, f"{x} is below the minimum {lo}")
        if hi is not None and x > hi:
            self.fail(path, f"{x} is above the maximum {hi}")
        return x

    def integer(self, v: Any, path: str, lo: int = 0) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(path, f"expected an integer, got {_kind(v)}")
        if v < lo:
            self.fail(path, f"{v} is below the minimum {lo}")
        return v

    def string(self, v: Any, path: str, choices: tuple[str, ...] | None = None) -> str:
        if not isinstance(v, str) or not v:
            self.fail(path, f"expected a non-empty string, got {_kind(v)}")
        if choices and v not in choices:
            self.fail(path, f"{v!r} is not one of {', '.join(choices)}")
        return v

    def ident(self, v: Any, path: str, kind: str) -> str:
        s = self.string(v, path)
        try:
            return check_id(kind, s)
        except ProtocolError as exc:
            self.fail(path, str(exc))

    def boolean(self, v: Any, path: str) -> bool:
        if not isinstance(v, bool):
            self.fail(path, f"expected true or false, got {_kind(v)}")
        return v

    def vector(self, v: Any, path: str, n: int | None = None, positive=False) -> tuple[float, ...]:
        if not isinstance(v, list):
            self.fail(path, f"expected a list of numbers, got {_kind(v)}")
        if n is not None and len(v) != n:
            self.fail(path, f"expected {n} numbers, got {len(v)}")
        return tuple(self.number(x, f"{path}[{i}]", positive=positive) for i, x in enumerate(v))

    def pose(self, v: Any, path: str) -> np.ndarray:
        d = self.mapping(v, path, set(), {"xyz", "rpy", "quat"})
        if "rpy" in d and "quat" in d:
            self.fail(path, "give either rpy or quat, not both")
        xyz = self.vector(d.get("xyz", [0, 0, 0]), _join(path, "xyz"), 3)
        if "quat" in d:
            q = self.vector(d["quat"], _join(path, "quat"), 4)
            n = math.sqrt(sum(x * x for x in q))
            if abs(n - 1.0) > 1e-6:
                self.fail(_join(path, "quat"), f"not a unit quaternion (norm {n:.9g}): a pose must be a rigid transform")
            try:
                return quat_matrix(xyz, q)
            except ValueError as exc:
                self.fail(_join(path, "quat"), str(exc))
        return pose_matrix(xyz, self.vector(d.get("rpy", [0, 0, 0]), _join(path, "rpy"), 3))

    def file(self, v: Any, path: str, base_dir: Path) -> str:
        s = self.string(v, path)
        if s.startswith(PACKAGE_PREFIX):
            try:
                p = Path(resolve_package(s))
            except FileNotFoundError as exc:
                self.fail(path, str(exc))
        else:
            p = Path(s) if os.path.isabs(s) else base_dir / s
        if not p.is_file():
            self.fail(path, f"file not found: {s!r} (looked at {p})")
        return str(p.resolve())


def _join(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def _kind(v: Any) -> str:
    if v is None:
        return "nothing (null)"
    return {dict: "a mapping", list: "a list", str: f"the string {v!r}", bool: f"the boolean {v}"}.get(
        type(v), f"{type(v).__name__} {v!r}"
    )


def load_cell(path: str | os.PathLike) -> Cell:
    """Read and validate a cell file; any problem raises CellError naming file, path and problem."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CellError(f"{p}: cell file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CellError(f"{p}: cannot read cell file: {exc}") from None
    return parse_cell(text, str(p), p.resolve().parent)


def parse_cell(text: str, file: str, base_dir: Path, *, urdf_joints=None) -> Cell:
    """Validate YAML text as a cell; relative files resolve against ``base_dir``."""
    doc = _Doc(file)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "<document>"
        raise CellError(f"{file}: {where}: not valid YAML: {getattr(exc, 'problem', exc)}") from None
    top = doc.mapping(data, "", {"cell", "robots"}, {"rate_hz", "max_pose_age_s", "obstacles", "policy", "sharding", "description"})
    name = doc.ident(top["cell"], "cell", "cell")
    rate = doc.number(top.get("rate_hz", 250), "rate_hz", lo=1, hi=2000)
    max_age = doc.number(top.get("max_pose_age_s", 0.1), "max_pose_age_s", positive=True)
    if not isinstance(top["robots"], list) or not top["robots"]:
        doc.fail("robots", f"expected a non-empty list of robots, got {_kind(top['robots'])}")
    load_joints = urdf_joints or urdf_summary
    robots: list[RobotSpec] = []
    for i, rv in enumerate(top["robots"]):
        robots.append(_robot(doc, rv, f"robots[{i}]", base_dir, load_joints))
    _unique(doc, [r.id for r in robots], "robots", "robot")
    obstacles = []
    ov = top.get("obstacles", [])
    if not isinstance(ov, list):
        doc.fail("obstacles", f"expected a list, got {_kind(ov)}")
    for i, o in enumerate(ov):
        obstacles.append(_obstacle(doc, o, f"obstacles[{i}]", base_dir))
    _unique(doc, [o.id for o in obstacles], "obstacles", "obstacle")
    if len(robots) == 1 and not obstacles:
        doc.fail("obstacles", "a cell with one robot needs at least one obstacle to keep a distance from")
    policy = _policy(doc, top.get("policy", {}), "policy")
    if policy.budget_ms is not None and policy.budget_ms > 1e3 / rate:
        doc.fail("policy.budget_ms", f"{policy.budget_ms:g} ms is more than the cycle period ({1e3 / rate:g} ms at rate_hz {rate:g}): "
                                     "a query must end within its cycle")
    sharding = _sharding(doc, top.get("sharding", {}), "sharding", {r.id: r for r in robots})
    return Cell(name, str(Path(file).resolve()) if Path(file).exists() else file, rate, max_age, tuple(robots), tuple(obstacles), policy, sharding, text)


def _unique(doc: _Doc, ids: list[str], path: str, what: str):
    seen = set()
    for i, x in enumerate(ids):
        if x in seen:
            doc.fail(f"{path}[{i}].id", f"duplicate {what} id {x!r}")
        seen.add(x)


def _robot(doc: _Doc, v: Any, path: str, base_dir: Path, load_joints) -> RobotSpec:
    d = doc.mapping(v, path, {"id", "urdf", "program"}, {"base", "geometry", "tool", "braking", "self_collision", "priority", "description"})
    rid = doc.ident(d["id"], _join(path, "id"), "robot")
    if rid == "obstacle":
        doc.fail(_join(path, "id"), "'obstacle' is reserved (other objects are named obstacle:<id>)")
    urdf = doc.file(d["urdf"], _join(path, "urdf"), base_dir)
    geometry = doc.string(d.get("geometry", "collision"), _join(path, "geometry"), ("collision", "visual"))
    base = doc.pose(d.get("base", {}), _join(path, "base"))
    try:
        joints, geo_links = load_joints(urdf)
    except Exception as exc:  # a URDF that does not parse is a cell error naming it
        doc.fail(_join(path, "urdf"), f"cannot read URDF {urdf}: {exc}")
    links = tuple(geo_links[geometry])
    if not links:
        doc.fail(_join(path, "geometry"), f"URDF has no {geometry} geometry")
    tool = None
    if d.get("tool") is not None:
        tp = _join(path, "tool")
        td = doc.mapping(d["tool"], tp, {"mesh", "link"}, {"pose"})
        mesh = doc.file(td["mesh"], _join(tp, "mesh"), base_dir)
        link = doc.string(td["link"], _join(tp, "link"))
        if link not in geo_links["all"]:
            doc.fail(_join(tp, "link"), f"URDF has no link {link!r}")
        tool = ToolSpec(mesh, link, doc.pose(td.get("pose", {}), _join(tp, "pose")))
    bd = doc.mapping(d.get("braking", {}), _join(path, "braking"), set(), {"decel", "jerk"})
    decel = doc.number(bd.get("decel", 3.0), _join(path, "braking.decel"), positive=True)
    jerk = doc.number(bd.get("jerk", 30.0), _join(path, "braking.jerk"), positive=True)
    program = _program(doc, d["program"], _join(path, "program"), joints)
    sp = _join(path, "self_collision")
    sd = doc.mapping(d.get("self_collision", {}), sp, set(), {"check", "allowed"})
    check = doc.boolean(sd.get("check", True), _join(sp, "check"))
    allowed = []
    av = sd.get("allowed", [])
    if not isinstance(av, list):
        doc.fail(_join(sp, "allowed"), f"expected a list of [link, link] pairs, got {_kind(av)}")
    names = links + (("tool",) if tool else ())
    for i, pair in enumerate(av):
        pp = f"{_join(sp, 'allowed')}[{i}]"
        if not isinstance(pair, list) or len(pair) != 2:
            doc.fail(pp, f"expected a pair [link, link], got {_kind(pair)}")
        for k, ln in enumerate(pair):
            if doc.string(ln, f"{pp}[{k}]") not in names:
                doc.fail(f"{pp}[{k}]", f"robot {rid} has no geometry link {ln!r} (links: {', '.join(names)})")
        if pair[0] == pair[1]:
            doc.fail(pp, f"a link is not paired with itself ({pair[0]!r})")
        allowed.append((str(pair[0]), str(pair[1])))
    priority = None if d.get("priority") is None else doc.integer(d["priority"], _join(path, "priority"), lo=0)
    return RobotSpec(rid, urdf, base, geometry, tuple(joints), links, tool, decel, jerk, program, check, tuple(allowed), priority)


def _program(doc: _Doc, v: Any, path: str, joints: list[JointSpec]) -> Program:
    d = doc.mapping(v, path, {"waypoints"}, {"loop"})
    loop = doc.boolean(d.get("loop", False), _join(path, "loop"))
    wps = d["waypoints"]
    if not isinstance(wps, list) or len(wps) < 1:
        doc.fail(_join(path, "waypoints"), f"expected a non-empty list of waypoints, got {_kind(wps)}")
    out = []
    last_t = None
    for i, w in enumerate(wps):
        wp = f"{path}.waypoints[{i}]"
        wd = doc.mapping(w, wp, {"q"}, {"t", "speed"})
        q = check_joints(doc, wd["q"], _join(wp, "q"), joints)
        t = speed = None
        if "t" in wd and "speed" in wd:
            doc.fail(wp, "give either t or speed, not both")
        if "t" in wd:
            t = doc.number(wd["t"], _join(wp, "t"), lo=0)
            if last_t is not None and t <= last_t:
                doc.fail(_join(wp, "t"), f"time {t} is not after the previous waypoint's {last_t}")
            last_t = t
        elif "speed" in wd:
            speed = doc.number(wd["speed"], _join(wp, "speed"), positive=True)
        elif i > 0:
            doc.fail(wp, "waypoint needs t (arrival time, s) or speed (max joint speed, rad/s)")
        out.append(Waypoint(q, t, speed))
    return Program(tuple(out), loop)


def check_joints(doc: _Doc | None, v: Any, path: str, joints: list[JointSpec] | tuple[JointSpec, ...]) -> tuple[float, ...]:
    """Validate a joint vector against count and limits (used by cell files and the CLI)."""
    doc = doc or _Doc("joints")
    q = doc.vector(v, path, len(joints))
    for j, x in zip(joints, q):
        if not (j.lower - 1e-9 <= x <= j.upper + 1e-9):
            doc.fail(path, f"joint {j.name} = {x} is outside its limits [{j.lower}, {j.upper}]")
    return q


def _obstacle(doc: _Doc, v: Any, path: str, base_dir: Path) -> ObstacleSpec:
    d = doc.mapping(v, path, {"id", "shape"}, {"size", "mesh", "pose", "dynamic", "motion", "description"})
    oid = doc.ident(d["id"], _join(path, "id"), "obstacle")
    shape = doc.string(d["shape"], _join(path, "shape"), ("box", "cylinder", "sphere", "mesh"))
    want = {"box": 3, "cylinder": 2, "sphere": 1, "mesh": None}[shape]
    mesh = None
    if shape == "mesh":
        if "mesh" not in d:
            doc.fail(_join(path, "mesh"), "missing required key for shape mesh")
        mesh = doc.file(d["mesh"], _join(path, "mesh"), base_dir)
        size = doc.vector(d.get("size", [1.0]), _join(path, "size"), 1, positive=True)
    else:
        if "mesh" in d:
            doc.fail(_join(path, "mesh"), f"only shape mesh takes a mesh file, not {shape}")
        if "size" not in d:
            doc.fail(_join(path, "size"), "missing required key")
        size = doc.vector(d["size"], _join(path, "size"), want, positive=True)
    dynamic = doc.boolean(d.get("dynamic", False), _join(path, "dynamic"))
    motion = None
    if d.get("motion") is not None:
        mp = _join(path, "motion")
        if not dynamic:
            doc.fail(mp, "only a dynamic obstacle can have a motion (set dynamic: true)")
        md = doc.mapping(d["motion"], mp, {"waypoints"}, {"loop"})
        wps = md["waypoints"]
        if not isinstance(wps, list) or len(wps) < 2:
            doc.fail(_join(mp, "waypoints"), f"expected a list of at least 2 poses with times, got {_kind(wps)}")
        pts, last = [], None
        for i, w in enumerate(wps):
            wp = f"{mp}.waypoints[{i}]"
            wd = doc.mapping(w, wp, {"t"}, {"xyz", "rpy", "quat"})
            t = doc.number(wd["t"], _join(wp, "t"), lo=0)
            if last is not None and t <= last:
                doc.fail(_join(wp, "t"), f"time {t} is not after the previous waypoint's {last}")
            last = t
            pts.append(MotionPoint(doc.pose({k: x for k, x in wd.items() if k != "t"}, wp), t))
        motion = Motion(tuple(pts), doc.boolean(md.get("loop", False), _join(mp, "loop")))
    pose = doc.pose(d.get("pose", {}), _join(path, "pose"))
    if motion is not None and "pose" not in d:
        pose = motion.points[0].pose
    return ObstacleSpec(oid, shape, size, mesh, pose, dynamic, motion)


def _policy(doc: _Doc, v: Any, path: str) -> PolicySpec:
    fields = {f: getattr(PolicySpec, f) for f in PolicySpec.__dataclass_fields__}
    d = doc.mapping(v, path, set(), set(fields))
    vals = dict(fields)
    for k, x in d.items():
        p = _join(path, k)
        if k == "kind":
            vals[k] = doc.string(x, p, POLICIES)
        elif k == "law":
            vals[k] = doc.string(x, p, LAWS)
        elif k == "auto_resume":
            vals[k] = doc.boolean(x, p)
        elif k == "recovery":
            vals[k] = doc.number(x, p, lo=1.0)
        elif k == "budget_ms":
            vals[k] = doc.number(x, p, positive=True)
        else:
            vals[k] = doc.number(x, p, lo=0.0)
    if not vals["d_min"] < vals["d_max"]:
        doc.fail(_join(path, "d_max"), f"d_max {vals['d_max']} must be above d_min {vals['d_min']}")
    if not vals["d_min"] < vals["d_bar"] <= vals["d_max"]:
        doc.fail(_join(path, "d_bar"), f"d_bar {vals['d_bar']} must lie in (d_min, d_max]")
    if vals["t_ref"] <= 0:
        doc.fail(_join(path, "t_ref"), "must be > 0")
    if not vals["self_d_min"] < vals["self_d_max"]:
        doc.fail(_join(path, "self_d_max"), f"self_d_max {vals['self_d_max']} must be above self_d_min {vals['self_d_min']}")
    return PolicySpec(**vals)


def _sharding(doc: _Doc, v: Any, path: str, robots: dict[str, RobotSpec]) -> dict[str, ShardSpec]:
    if not isinstance(v, dict):
        doc.fail(path, f"expected a mapping of robot id to shards, got {_kind(v)}")
    out = {}
    for rid, sv in v.items():
        p = _join(path, str(rid))
        if rid not in robots:
            doc.fail(p, f"no robot {rid!r} in this cell")
        links = robots[rid].all_links
        if isinstance(sv, int) and not isinstance(sv, bool):
            n = doc.integer(sv, p, lo=1)
            if n > len(links):
                doc.fail(p, f"{n} shards for {len(links)} links")
            out[rid] = ShardSpec(n, None)
            continue
        if not isinstance(sv, list) or not sv:
            doc.fail(p, f"expected a shard count or a list of link lists, got {_kind(sv)}")
        groups = []
        seen: dict[str, int] = {}
        for k, g in enumerate(sv):
            gp = f"{p}[{k}]"
            if not isinstance(g, list) or not g:
                doc.fail(gp, f"expected a non-empty list of link names, got {_kind(g)}")
            for m, ln in enumerate(g):
                doc.string(ln, f"{gp}[{m}]")
                if ln not in links:
                    doc.fail(f"{gp}[{m}]", f"robot {rid} has no link {ln!r} (links: {', '.join(links)})")
                if ln in seen:
                    doc.fail(f"{gp}[{m}]", f"link {ln!r} is already in shard {seen[ln]}")
                seen[ln] = k
            groups.append(tuple(g))
        left = [ln for ln in links if ln not in seen]
        if left:
            doc.fail(p, f"links not in any shard: {', '.join(left)}")
        out[rid] = ShardSpec(len(groups), tuple(groups))
    return out


def shard_links(cell: Cell, rid: str, k: int, n: int) -> tuple[str, ...]:
    """Links of shard k of n (0-based) of a robot: the cell's lists, else round-robin in link order."""
    spec = cell.shards(rid)
    links = cell.robot(rid).all_links
    if not 0 <= k < n:
        raise ValueError(f"shard {k} outside 0..{n - 1}")
    if spec.links is not None and spec.count == n:
        return spec.links[k]
    if n > len(links):
        raise ValueError(f"{n} shards for {len(links)} links of {rid}")
    return tuple(links[i] for i in range(k, len(links), n))

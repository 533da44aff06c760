"""Foxglove's 3D view of a cell, as JSON messages of Foxglove's well-known schemas: for traces (the recorder) and live (`cellguard foxglove`).

The bodies' meshes once (a foxglove.SceneUpdate, one entity per body locked to its own frame), each
joint cycle's frames (a foxglove.FrameTransforms putting every body's frame in the "cell" frame),
each robot's closest segment (a SceneUpdate in "cell"), and the JSON schemas of those messages.
"""

from __future__ import annotations

import json
import math

from protocol import keys
from protocol.messages import FOXGLOVE_OF_KIND

# Never Zenoh samples: in a trace channels of kind "viz" (replay leaves them out), live topics of `cellguard foxglove`.
SCENE_UPDATE = FOXGLOVE_OF_KIND["viz_closest"]
VIZ_LIFETIME_NS = 500_000_000  # a segment no newer Closest replaces fades after this


def viz_topic(cell: str) -> str:
    return keys.viz_closest(cell)


# The cell's bodies, also channels of the trace only (kind "viz"): their meshes once, as a
# foxglove.SceneUpdate with one entity per body in the body's own frame, and every joint cycle a
# foxglove.FrameTransforms that puts each body's frame in the "cell" frame (Foxglove moves the meshes).
FRAME_TRANSFORMS = FOXGLOVE_OF_KIND["viz_transforms"]
CELL_FRAME = "cell"
SCENE_MAX_TRIANGLES = 20_000  # a body with more is decimated for the scene (the JSON would pass ~1 MB a body)
PENDING_CYCLES = 64  # joint cycles waiting for their other robots' joints, at most


def viz_bodies_topic(cell: str) -> str:
    """The SceneUpdate with every body's mesh, written once per trace."""
    return keys.viz_bodies(cell)


def viz_transforms_topic(cell: str) -> str:
    """The FrameTransforms of every joint cycle: each body's frame in the cell frame."""
    return keys.viz_transforms(cell)


def body_frame(body: str) -> str:
    """The Foxglove frame of a body: "ur5:wrist_3_link" -> "ur5/wrist_3_link", "obstacle:block" -> "obstacle/block"."""
    return body.replace(":", "/", 1)


def _obj(title: str, props: dict, description: str = "") -> dict:
    out = {"title": title, "type": "object", "properties": props}
    if description:
        out["description"] = description
    return out


def _nums(*names: str) -> dict:
    return {n: {"type": "number"} for n in names}


def scene_update_schema() -> dict:
    """JSON schema of the foxglove.SceneUpdate fields closest_scene fills (Foxglove's well-known message layout)."""
    vec = _obj("foxglove.Vector3", _nums("x", "y", "z"))
    point = _obj("foxglove.Point3", _nums("x", "y", "z"))
    quat = _obj("foxglove.Quaternion", _nums("x", "y", "z", "w"))
    pose = _obj("foxglove.Pose", {"position": vec, "orientation": quat})
    color = _obj("foxglove.Color", _nums("r", "g", "b", "a"))
    nonneg = {"type": "integer", "minimum": 0}
    time_ = _obj("time", {"sec": nonneg, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}})
    duration = _obj("duration", {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}})
    arr = lambda items: {"type": "array", "items": items}  # noqa: E731
    line = _obj("foxglove.LinePrimitive", {
        "type": {"title": "foxglove.LineType", "oneOf": [{"title": t, "const": i} for i, t in enumerate(("LINE_STRIP", "LINE_LOOP", "LINE_LIST"))]},
        "pose": pose, "thickness": {"type": "number"}, "scale_invariant": {"type": "boolean"}, "points": arr(point),
        "color": color, "colors": arr(color), "indices": arr(nonneg),
    })
    sphere = _obj("foxglove.SpherePrimitive", {"pose": pose, "size": vec, "color": color})
    text = _obj("foxglove.TextPrimitive", {"pose": pose, "billboard": {"type": "boolean"}, "font_size": {"type": "number"},
                                          "scale_invariant": {"type": "boolean"}, "color": color, "text": {"type": "string"}})
    kv = _obj("foxglove.KeyValuePair", {"key": {"type": "string"}, "value": {"type": "string"}})
    triangles = _obj("foxglove.TriangleListPrimitive", {"pose": pose, "points": arr(point), "color": color, "colors": arr(color),
                                                       "indices": arr(nonneg)})
    entity = _obj("foxglove.SceneEntity", {
        "timestamp": time_, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": duration,
        "frame_locked": {"type": "boolean"}, "metadata": arr(kv), "lines": arr(line), "spheres": arr(sphere), "texts": arr(text),
        "triangles": arr(triangles), **{k: arr({"type": "object"}) for k in ("arrows", "cubes", "cylinders", "models")},
    })
    deletion = _obj("foxglove.SceneEntityDeletion", {"timestamp": time_, "type": {"type": "integer"}, "id": {"type": "string"}})
    schema = _obj(SCENE_UPDATE, {"deletions": arr(deletion), "entities": arr(entity)},
                  "cellguard: the closest-point segment of each robot (derived from Closest) or the cell's bodies, each in its own frame")
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return schema


RED, AMBER, GREEN = (0.9, 0.1, 0.1), (1.0, 0.65, 0.0), (0.1, 0.8, 0.2)


def zone_rgb(d: float, d_min: float, d_max: float) -> tuple[float, float, float]:
    """Red at or under d_min, amber inside the warning zone, green beyond d_max."""
    return RED if d <= d_min else AMBER if d < d_max else GREEN


def override_rgb(value: float, hold: bool) -> tuple[float, float, float]:
    """Red on HOLD, else from amber at override 0 to green at full speed."""
    if hold:
        return RED
    v = min(max(float(value), 0.0), 1.0)
    return tuple(a + (b - a) * v for a, b in zip(AMBER, GREEN))


def closest_scene(msg, d_min: float, d_max: float, rgb: tuple[float, float, float] | None = None) -> bytes:
    """A foxglove.SceneUpdate showing a Closest in the cell frame: the witness segment, its end points and a label.

    Coloured ``rgb``, by default by its zone (zone_rgb).
    """
    d = msg.distance
    rgb = zone_rgb(d, d_min, d_max) if rgb is None else rgb
    color = {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": 1.0}
    p, q = msg.point, msg.other_point
    ident = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}

    def at(v):
        return {"position": {"x": v[0], "y": v[1], "z": v[2]}, "orientation": ident["orientation"]}

    mid = tuple((a + b) / 2 for a, b in zip(p, q))
    sec, nsec = divmod(msg.stamp_ns, 1_000_000_000)
    ball = {"x": 0.015, "y": 0.015, "z": 0.015}
    entity = {
        "timestamp": {"sec": sec, "nsec": nsec},
        "frame_id": "cell",
        "id": f"closest/{msg.robot}",
        "lifetime": {"sec": 0, "nsec": VIZ_LIFETIME_NS},
        "frame_locked": False,
        "metadata": [{"key": "robot", "value": msg.robot}, {"key": "cycle", "value": str(msg.cycle)},
                     {"key": "distance", "value": f"{d:.6f}"}, {"key": "link", "value": msg.link}, {"key": "other", "value": msg.other}],
        "lines": [{"type": 0, "pose": ident, "thickness": 3.0, "scale_invariant": True,
                   "points": [{"x": p[0], "y": p[1], "z": p[2]}, {"x": q[0], "y": q[1], "z": q[2]}],
                   "color": color, "colors": [], "indices": []}],
        "spheres": [{"pose": at(p), "size": ball, "color": color}, {"pose": at(q), "size": ball, "color": color}],
        "texts": [{"pose": at(mid), "billboard": True, "font_size": 14.0, "scale_invariant": True, "color": color,
                   "text": f"{msg.robot} {d * 1000:.0f} mm: {msg.link} -> {msg.other}"}],
        "arrows": [], "cubes": [], "cylinders": [], "triangles": [], "models": [],
    }
    return json.dumps({"deletions": [], "entities": [entity]}, separators=(",", ":")).encode()


def frame_transforms_schema() -> dict:
    """JSON schema of foxglove.FrameTransforms (Foxglove's well-known message layout)."""
    vec = _obj("foxglove.Vector3", _nums("x", "y", "z"))
    quat = _obj("foxglove.Quaternion", _nums("x", "y", "z", "w"))
    time_ = _obj("time", {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}})
    tf = _obj("foxglove.FrameTransform", {"timestamp": time_, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
                                          "translation": vec, "rotation": quat})
    schema = _obj(FRAME_TRANSFORMS, {"transforms": {"type": "array", "items": tf}},
                  "cellguard: every body's frame in the cell frame at one joint cycle, derived by the recorder from JointState")
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return schema


def pose_row(T) -> tuple[float, ...]:
    """(x, y, z, qx, qy, qz, qw) of a 4x4 pose (its rows as lists or an array): translation and unit quaternion.

    Shepperd's method: the branch picked by the largest of 4w², 4x², 4y², 4z², so never a small divisor.
    Plain floats: for one pose this is ten times faster than numpy's array operations.
    """
    (a, b, c, tx), (d, e, f, ty), (g, h, i, tz) = (row[:4] for row in T[:3])
    if a + e + i > 0.0:
        s = 2.0 * math.sqrt(1.0 + a + e + i)
        return tx, ty, tz, (h - f) / s, (c - g) / s, (d - b) / s, 0.25 * s
    if a >= e and a >= i:
        s = 2.0 * math.sqrt(1.0 + a - e - i)
        return tx, ty, tz, 0.25 * s, (b + d) / s, (c + g) / s, (h - f) / s
    if e >= i:
        s = 2.0 * math.sqrt(1.0 + e - a - i)
        return tx, ty, tz, (b + d) / s, 0.25 * s, (f + h) / s, (c - g) / s
    s = 2.0 * math.sqrt(1.0 + i - a - e)
    return tx, ty, tz, (c + g) / s, (f + h) / s, 0.25 * s, (d - b) / s


_LINK_RGB = ((0.55, 0.66, 0.80), (0.62, 0.74, 0.62), (0.80, 0.70, 0.55))  # per robot, cycling (as cellguard view)
_TOOL_RGB = (0.62, 0.20, 0.85)  # violet: where the torch or gripper points
_OBSTACLE_RGBA = (0.60, 0.50, 0.40, 0.6)
# one FrameTransform, numbers with 12 significant digits (well under 1e-9 m and rad here, a third shorter than repr)
_TF = ('{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":"' + CELL_FRAME + '","child_frame_id":%s,'
       '"translation":{"x":%.12g,"y":%.12g,"z":%.12g},"rotation":{"x":%.12g,"y":%.12g,"z":%.12g,"w":%.12g}}')


class CellBodies:
    """The cell's bodies for a trace: their meshes once (``scene``), their frames per joint cycle (``joints``).

    Geometry only from ``services.common.bodies``: ``body_meshes`` for the meshes in their own
    frames, ``body_poses`` (forward kinematics, no distance query) for the frames of a cycle once
    every robot's joints of that cycle are in. Dynamic obstacles are where their last ObstaclePose
    put them, the others where the cell file does. With ``period_ns`` a whole cycle stamped less than that after
    the last one given frames is passed over (a view at a viewer's rate, not the loop's).
    """

    def __init__(self, cell, models=None, period_ns: int = 0):
        from services.common.bodies import body_meshes, models_of

        self.cell = cell
        self.models = models_of(cell, models)
        self.meshes = body_meshes(cell, self.models)  # also settles each model's geometry links
        self.frames = {name: json.dumps(body_frame(name)) for name in self.meshes}
        self.robots = frozenset(r.id for r in cell.robots)
        self.dynamic = frozenset(o.id for o in cell.obstacles if o.dynamic)
        self.obstacles: dict[str, object] = {}  # dynamic obstacle -> 4x4 from its last ObstaclePose
        self.skipped = 0  # cycles or poses that could not be posed (malformed values): left out of the view
        self._pending: dict[int, dict[str, tuple]] = {}  # cycle -> robot -> (positions, stamp_ns)
        self.period_ns = period_ns
        self._next_ns: int | None = None  # the earliest stamp of the next cycle given frames

    def scene(self, stamp_ns: int) -> bytes:
        """A foxglove.SceneUpdate with one entity per body: its triangles in its own frame, locked to that frame."""
        from services.common.robot import TOOL_LINK

        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        ident = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
        index = {r.id: i for i, r in enumerate(self.cell.robots)}
        entities = []
        for name, mesh in self.meshes.items():
            owner, _, part = name.partition(":")
            if owner in index:
                rgb = _TOOL_RGB if part == TOOL_LINK else _LINK_RGB[index[owner] % len(_LINK_RGB)]
                rgba = (*rgb, 1.0)
            else:
                rgba = _OBSTACLE_RGBA
            v, f = mesh.vertices, mesh.faces
            meta = [{"key": "body", "value": name}, {"key": "triangles", "value": str(len(f))}]
            if len(f) > SCENE_MAX_TRIANGLES:
                # Only for the picture, never for a distance: more triangles than this would make the
                # one-off JSON message megabytes per body, so such a body is shown decimated.
                from services.tools.view import decimated

                v, f = decimated(mesh, SCENE_MAX_TRIANGLES)
                meta.append({"key": "decimated_to", "value": str(len(f))})
            # vertices to the micrometre: only for drawing, and half the JSON of full precision
            pts = [{"x": x, "y": y, "z": z} for x, y, z in (v.round(6) + 0.0).tolist()]
            entities.append({
                "timestamp": {"sec": sec, "nsec": nsec}, "frame_id": body_frame(name), "id": f"body/{body_frame(name)}",
                "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": True, "metadata": meta,
                "triangles": [{"pose": ident, "points": pts, "color": dict(zip("rgba", map(float, rgba))), "colors": [],
                               "indices": f.reshape(-1).tolist()}],
                "lines": [], "spheres": [], "texts": [], "arrows": [], "cubes": [], "cylinders": [], "models": [],
            })
        return json.dumps({"deletions": [], "entities": entities}, separators=(",", ":")).encode()

    def obstacle(self, msg) -> None:
        """Take a dynamic obstacle's pose (ObstaclePose); a pose that is no rigid transform is skipped."""
        if msg.cell != self.cell.name or msg.obstacle not in self.dynamic:
            return
        from services.common.cell import quat_matrix

        try:
            T = quat_matrix(msg.position, msg.orientation)
        except ValueError:
            T = None
        if T is None or not all(map(math.isfinite, T.flat)):
            self.skipped += 1
            return
        self.obstacles[msg.obstacle] = T

    def joints(self, msg) -> tuple[int, bytes] | None:
        """Take a JointState (an element of a CellJoints); when it completes its cycle, ``(stamp_ns, FrameTransforms JSON)`` of that cycle."""
        if msg.cell != self.cell.name or msg.robot not in self.robots:
            return None
        got = self._pending.get(msg.cycle)
        if got is None:
            got = self._pending[msg.cycle] = {}
            while len(self._pending) > PENDING_CYCLES:  # a robot whose joints stopped coming: forget its oldest cycles
                del self._pending[next(iter(self._pending))]
        got[msg.robot] = (msg.positions, msg.stamp_ns)
        if len(got) < len(self.robots):
            return None
        for c in [c for c in self._pending if c <= msg.cycle]:  # this cycle, and earlier ones that can no longer be whole
            del self._pending[c]
        stamp = max(t for _, t in got.values())
        if self._next_ns is not None and self._next_ns - self.period_ns <= stamp < self._next_ns:
            return None  # within the period of the last frames (a stamp before them is a new timeline: drawn)
        from services.common.bodies import body_poses

        try:
            poses = body_poses(self.cell, self.models, {rid: q for rid, (q, _) in got.items()}, self.obstacles)
        except ValueError:  # malformed joints (count, non-finite): the recording goes on without this cycle's view
            self.skipped += 1
            return None
        rows = {name: pose_row(T[:3].tolist()) for name, T in poses.items()}
        if not math.isfinite(sum(map(sum, rows.values()))):  # finite joints far out of range can overflow
            self.skipped += 1
            return None
        times = {owner: divmod(int(t), 1_000_000_000) for owner, (_, t) in got.items()}
        times["obstacle"] = divmod(int(stamp), 1_000_000_000)
        parts = [_TF % (*times[name.partition(":")[0]], self.frames[name], *row) for name, row in rows.items()]
        self._next_ns = stamp + self.period_ns
        return stamp, ('{"transforms":[' + ",".join(parts) + "]}").encode()


# ----------------------------------------------------------------------------- log lines

LOG = FOXGLOVE_OF_KIND["viz_log"]
LOG_LEVELS = {"unknown": 0, "debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}  # foxglove.LogLevel


def log_schema() -> dict:
    """JSON schema of foxglove.Log (Foxglove's well-known message layout)."""
    time_ = _obj("time", {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}})
    level = {"title": "foxglove.LogLevel", "oneOf": [{"title": k.upper(), "const": v} for k, v in LOG_LEVELS.items()]}
    schema = _obj(LOG, {"timestamp": time_, "level": level, "message": {"type": "string"}, "name": {"type": "string"},
                        "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}},
                  "cellguard: holds, releases and controller state changes")
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return schema


def log_line(stamp_ns: int, level: str, message: str, name: str) -> bytes:
    """A foxglove.Log message."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return json.dumps({"timestamp": {"sec": sec, "nsec": nsec}, "level": LOG_LEVELS[level], "message": message, "name": name,
                       "file": "", "line": 0}, separators=(",", ":")).encode()

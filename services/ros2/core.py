"""The ROS 2 view as a pure step: a cell's samples in, CDR messages for ROS 2 topics out; ROS 2 resume requests in, Resume out.

Per robot, under ``/cellguard/<cell>/<robot>/``: ``joint_states`` (sensor_msgs/msg/JointState, the
URDF's joint names, positions and velocities), ``closest`` (visualization_msgs/msg/Marker, the
closest segment in frame ``cell`` coloured by the override), ``override`` (std_msgs/msg/Float64,
0..1), ``state`` (std_msgs/msg/String, the controller's); and ``resume`` (std_msgs/msg/Empty), which
it takes: each message there is one Resume for the decider. Header stamps are the messages' own.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol import keys
from protocol.errors import ProtocolError
from protocol.messages import CellJoints, Closest, JointState, Override, Resume, decode
from services.common.foxglove_view import CELL_FRAME, override_rgb, zone_rgb
from services.ros2.rmw_zenoh import ros_name

JOINT_STATE = "sensor_msgs/msg/JointState"
MARKER = "visualization_msgs/msg/Marker"
FLOAT64 = "std_msgs/msg/Float64"
STRING = "std_msgs/msg/String"
EMPTY = "std_msgs/msg/Empty"
MARKER_LIFETIME_NS = 500_000_000  # a segment no newer Closest replaces fades after this (as in Foxglove)
LINE_WIDTH_M = 0.005


@dataclass(frozen=True)
class Topic:
    name: str  # the ROS 2 topic, e.g. /cellguard/two_arm/ur5/joint_states
    ros_type: str
    robot: str


@dataclass(frozen=True)
class Out:
    topic: str
    cdr: bytes
    stamp_ns: int


def typestore():
    """The ROS 2 message types (Jazzy) with their CDR codec and RIHS01 type hashes (rosbags)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


class Ros2Bridge:
    """Folds a cell's joints, closest and overrides into ROS 2 messages.

    :param cell: the cell; its robots give the topics and the joint names.
    :param store: a rosbags typestore (``typestore()`` when None).
    """

    def __init__(self, cell, store=None):
        self.cell = cell
        self.store = store if store is not None else typestore()
        self.prefix = f"/cellguard/{ros_name(cell.name)}"
        self.published: list[Topic] = []
        self.subscribed: list[Topic] = []
        self._topic: dict[tuple[str, str], str] = {}  # (robot, what) -> topic
        self._robot_of_resume: dict[str, str] = {}
        seen: dict[str, str] = {}
        for r in cell.robots:
            name = ros_name(r.id)
            if name in seen:
                raise ValueError(f"robots {seen[name]!r} and {r.id!r} are both {name!r} as ROS 2 names")
            seen[name] = r.id
            for what, ros_type in (("joint_states", JOINT_STATE), ("closest", MARKER), ("override", FLOAT64), ("state", STRING)):
                t = Topic(f"{self.prefix}/{name}/{what}", ros_type, r.id)
                self.published.append(t)
                self._topic[(r.id, what)] = t.name
            t = Topic(f"{self.prefix}/{name}/resume", EMPTY, r.id)
            self.subscribed.append(t)
            self._robot_of_resume[t.name] = r.id
        self.joint_names = {r.id: list(r.joint_names) for r in cell.robots}
        self.marker_id = {r.id: i for i, r in enumerate(cell.robots)}
        self.override: dict[str, Override] = {}
        self.rejected = 0
        t = self.store.types
        self._JointState, self._Marker, self._Float64, self._String = t[JOINT_STATE], t[MARKER], t[FLOAT64], t[STRING]
        self._Header, self._Time, self._Duration = t["std_msgs/msg/Header"], t["builtin_interfaces/msg/Time"], t["builtin_interfaces/msg/Duration"]
        self._Pose, self._Point, self._Quat = t["geometry_msgs/msg/Pose"], t["geometry_msgs/msg/Point"], t["geometry_msgs/msg/Quaternion"]
        self._Vector3, self._Color = t["geometry_msgs/msg/Vector3"], t["std_msgs/msg/ColorRGBA"]
        self._Image, self._MeshFile = t["sensor_msgs/msg/CompressedImage"], t["visualization_msgs/msg/MeshFile"]

    def type_hash(self, ros_type: str) -> str:
        return self.store.hash_rihs01(ros_type)

    def subscriptions(self) -> list[str]:
        name = self.cell.name
        return [keys.joints(name), keys.all_closest(name), keys.all_overrides(name)]

    # cellguard -> ROS 2 ------------------------------------------------------------------

    def on_sample(self, key: str, payload: bytes) -> list[Out]:
        """The ROS 2 messages a sample makes; one that is not a message of this cell's robots makes none (and counts)."""
        try:
            k = keys.parse(key)
            cls = {"joints": CellJoints, "closest": Closest, "override": Override}.get(k.kind)
            if cls is None or k.cell != self.cell.name or (k.kind != "joints" and k.robot not in self.joint_names):
                raise ProtocolError(f"{key}: not a key the bridge shows")
            msg = decode(payload, cls)
            if msg.cell != k.cell or (k.kind != "joints" and msg.robot != k.robot):
                raise ProtocolError(f"{key}: a message of another robot or cell")
        except ProtocolError:
            self.rejected += 1
            return []
        if k.kind == "joints":
            return [o for js in msg.robots for o in self._joints(js)]  # each robot's own topics
        if k.kind == "closest":
            return [self._marker(msg)]
        self.override[msg.robot] = msg
        return [Out(self._topic[(msg.robot, "override")], self._cdr(self._Float64(data=float(msg.value)), FLOAT64), msg.stamp_ns)]

    def _header(self, stamp_ns: int, frame: str):
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        return self._Header(stamp=self._Time(sec=sec, nanosec=nsec), frame_id=frame)

    def _cdr(self, msg, ros_type: str) -> bytes:
        return bytes(self.store.serialize_cdr(msg, ros_type))

    def _joints(self, js: JointState) -> list[Out]:
        import numpy as np

        names = self.joint_names.get(js.robot)
        if names is None or len(js.positions) != len(names) or len(js.velocities) != len(names):
            self.rejected += 1  # a JointState of no robot of the cell, or that does not fit it: nothing a ROS 2 tool could use
            return []
        msg = self._JointState(header=self._header(js.stamp_ns, ""), name=names, position=np.array(js.positions, dtype=np.float64),
                               velocity=np.array(js.velocities, dtype=np.float64), effort=np.zeros(0, dtype=np.float64))
        return [Out(self._topic[(js.robot, "joint_states")], self._cdr(msg, JOINT_STATE), js.stamp_ns),
                Out(self._topic[(js.robot, "state")], self._cdr(self._String(data=js.state), STRING), js.stamp_ns)]

    def _marker(self, c: Closest) -> Out:
        import numpy as np

        ov = self.override.get(c.robot)
        pol = self.cell.policy
        rgb = override_rgb(ov.value, ov.hold) if ov is not None else zone_rgb(c.distance, pol.d_min, pol.d_max)
        life_s, life_ns = divmod(MARKER_LIFETIME_NS, 1_000_000_000)
        m = self._Marker(
            header=self._header(c.stamp_ns, CELL_FRAME), ns="cellguard/closest", id=self.marker_id[c.robot],
            type=self._Marker.LINE_LIST, action=self._Marker.ADD,
            pose=self._Pose(position=self._Point(x=0.0, y=0.0, z=0.0), orientation=self._Quat(x=0.0, y=0.0, z=0.0, w=1.0)),
            scale=self._Vector3(x=LINE_WIDTH_M, y=0.0, z=0.0), color=self._Color(r=rgb[0], g=rgb[1], b=rgb[2], a=1.0),
            lifetime=self._Duration(sec=life_s, nanosec=life_ns), frame_locked=False,
            points=[self._Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in (c.point, c.other_point)], colors=[],
            texture_resource="", texture=self._Image(header=self._header(0, ""), format="", data=np.zeros(0, dtype=np.uint8)),
            uv_coordinates=[], text=f"{c.robot} {c.distance * 1000:.0f} mm: {c.link} -> {c.other}", mesh_resource="",
            mesh_file=self._MeshFile(filename="", data=np.zeros(0, dtype=np.uint8)), mesh_use_embedded_materials=False,
        )
        return Out(self._topic[(c.robot, "closest")], self._cdr(m, MARKER), c.stamp_ns)

    # ROS 2 -> cellguard ------------------------------------------------------------------

    def on_resume(self, topic: str, cdr: bytes, now_ns: int, source: str) -> tuple[str, Resume] | None:
        """A message on a robot's resume topic as the (key, Resume) to put for the decider; None when it is not one."""
        robot = self._robot_of_resume.get(topic)
        try:
            self.store.deserialize_cdr(bytes(cdr), EMPTY)
        except Exception:  # rosbags raises several kinds on a short or foreign buffer
            robot = None
        if robot is None:
            self.rejected += 1
            return None
        return keys.resume(self.cell.name, robot), Resume(cell=self.cell.name, robot=robot, stamp_ns=int(now_ns), source=source)

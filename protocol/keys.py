"""Every Zenoh key expression of cellguard, built and parsed in one place."""

from __future__ import annotations

import re
from dataclasses import dataclass

from protocol.errors import ProtocolError

ROOT = "cellguard"
# Zenoh chunks must not contain the wildcard or separator characters; keep ids tame.
_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def check_id(kind: str, value: str) -> str:
    """Return ``value`` if it is a valid id chunk, else raise ProtocolError naming it."""
    if not isinstance(value, str) or not _ID.match(value):
        raise ProtocolError(f"invalid {kind} id {value!r}: expected 1-64 of [A-Za-z0-9_.-]")
    return value


def prefix(cell: str) -> str:
    return f"{ROOT}/{check_id('cell', cell)}"


def everything(cell: str) -> str:
    """Key expression matching every key of a cell (what the recorder subscribes to)."""
    return f"{prefix(cell)}/**"


def joints(cell: str) -> str:
    """Every robot's joints of one gateway cycle (CellJoints): one key, one message a cycle for the whole cell."""
    return f"{prefix(cell)}/joints"


def shard_name(k: int, n: int) -> str:
    """The <shard> chunk of a distance key: shard k (0-based) of a robot's links split n ways, e.g. "0of2"."""
    if not 0 <= k < n:
        raise ProtocolError(f"invalid shard {k} of {n}: expected 0 <= k < n")
    return f"{k}of{n}"


def parse_shard_name(shard: str) -> tuple[int, int]:
    """Inverse of shard_name: "1of2" -> (1, 2); anything else raises ProtocolError naming it."""
    k, sep, n = shard.partition("of") if isinstance(shard, str) and shard.isascii() else ("", "", "")
    # shard_name's own form only: no sign, no leading zeros, k below n
    if sep and k.isdigit() and n.isdigit() and 0 <= int(k) < int(n) and shard == f"{int(k)}of{int(n)}":
        return int(k), int(n)
    raise ProtocolError(f"invalid shard {shard!r}: expected \"<k>of<n>\" with 0 <= k < n")


def distance(cell: str, robot: str, shard: str) -> str:
    return f"{prefix(cell)}/robot/{check_id('robot', robot)}/distance/{check_id('shard', shard)}"


def closest(cell: str, robot: str) -> str:
    return f"{prefix(cell)}/robot/{check_id('robot', robot)}/closest"


def override(cell: str, robot: str) -> str:
    return f"{prefix(cell)}/robot/{check_id('robot', robot)}/override"


def resume(cell: str, robot: str) -> str:
    return f"{prefix(cell)}/robot/{check_id('robot', robot)}/resume"


def all_resume(cell: str) -> str:
    return f"{prefix(cell)}/robot/*/resume"


def command(cell: str, robot: str) -> str:
    return f"{prefix(cell)}/robot/{check_id('robot', robot)}/command"


def obstacle_pose(cell: str, obstacle: str) -> str:
    return f"{prefix(cell)}/obstacle/{check_id('obstacle', obstacle)}/pose"


def sim_truth(cell: str) -> str:
    return f"{prefix(cell)}/sim/truth"


def viz_closest(cell: str) -> str:
    """Recording-only topic: a 3D view (foxglove.SceneUpdate) of each robot's closest-point segment."""
    return f"{prefix(cell)}/viz/closest"


def viz_bodies(cell: str) -> str:
    """Recording-only topic: every body's mesh in its own frame (foxglove.SceneUpdate), once."""
    return f"{prefix(cell)}/viz/bodies"


def viz_transforms(cell: str) -> str:
    """Recording-only topic: every body's frame in the cell frame at one joint cycle (foxglove.FrameTransforms)."""
    return f"{prefix(cell)}/viz/transforms"


def viz_log(cell: str) -> str:
    """Live-view-only topic of `cellguard foxglove`: holds, releases and controller state changes (foxglove.Log)."""
    return f"{prefix(cell)}/viz/log"


def alive(cell: str, service: str, instance: str) -> str:
    return f"{prefix(cell)}/alive/{check_id('service', service)}/{check_id('instance', instance)}"


def cell_description(cell: str) -> str:
    return f"{prefix(cell)}/cell"


def all_distances(cell: str, robot: str | None = None) -> str:
    who = "*" if robot is None else check_id("robot", robot)
    return f"{prefix(cell)}/robot/{who}/distance/*"


def all_closest(cell: str) -> str:
    return f"{prefix(cell)}/robot/*/closest"


def all_overrides(cell: str) -> str:
    return f"{prefix(cell)}/robot/*/override"


def all_commands(cell: str) -> str:
    return f"{prefix(cell)}/robot/*/command"


def all_obstacle_poses(cell: str) -> str:
    return f"{prefix(cell)}/obstacle/*/pose"


def all_alive(cell: str) -> str:
    return f"{prefix(cell)}/alive/**"


@dataclass(frozen=True)
class Key:
    """A parsed key: ``kind`` is one of KINDS, the other fields are set where the kind has them."""

    cell: str
    kind: str
    robot: str | None = None
    shard: str | None = None
    obstacle: str | None = None
    service: str | None = None
    instance: str | None = None


KINDS = ("joints", "distance", "closest", "override", "command", "resume", "obstacle_pose", "sim_truth", "viz_closest", "viz_bodies",
         "viz_transforms", "viz_log", "alive", "cell")


# Key kind -> (who puts it, what it is): the README's key table is generated from this (protocol.describe).
ABOUT: dict[str, tuple[str, str]] = {
    "joints": ("gateway", "every robot's joints at one controller cycle, one message a cycle"),
    "distance": ("worker", "one shard's minimum distance of a robot's links at one cycle"),
    "closest": ("aggregator", "a robot's closest link at one cycle, with the witness points' kinematics"),
    "override": ("decider", "a robot's speed override (or HOLD) and why"),
    "command": ("gateway", "what the gateway sent the controller for a robot and its answer"),
    "resume": ("`cellguard resume`", "an operator's request to release a latched HOLD"),
    "obstacle_pose": ("sim (scripted motion), any sensor or PLC", "a dynamic obstacle's pose"),
    "sim_truth": ("sim `--truth`", "ground-truth joints at every simulator tick, 10 ticks a sample"),
    "viz_closest": ("recorder (trace), `cellguard foxglove` (live); never on Zenoh", "each robot's closest segment as a 3D scene entity"),
    "viz_bodies": ("recorder (trace), `cellguard foxglove` (live); never on Zenoh", "every body's mesh in its own frame"),
    "viz_transforms": ("recorder (trace), `cellguard foxglove` (live); never on Zenoh",
                       "every body's frame in the cell frame at one joint cycle"),
    "viz_log": ("`cellguard foxglove` (live); never on Zenoh", "holds, releases and controller state changes as log lines"),
    "alive": ("every service", "a liveliness token while the service runs"),
    "cell": ("router `--cell`", "a queryable answering with the cell file and its meshes"),
}

# Placeholder ids that sample() puts in a key's variable chunks, and the names it shows them by.
_SAMPLE = {"robot": "ROBOT", "shard": "SHARD", "obstacle": "OBSTACLE", "service": "SERVICE", "instance": "INSTANCE"}


def pattern(kind: str) -> str:
    """The layout of a kind's keys with its variable chunks named: "cellguard/<cell>/robot/<robot>/closest"."""
    key = build(Key("CELL", kind, **_SAMPLE))
    names = {v: f"<{k}>" for k, v in _SAMPLE.items()} | {"CELL": "<cell>"}
    return "/".join(names.get(chunk, chunk) for chunk in key.split("/"))


def parse(key: str) -> Key:
    """Parse a concrete key of DESIGN.md; anything else raises ProtocolError naming the key."""
    if not isinstance(key, str):
        raise ProtocolError(f"key must be a string, got {type(key).__name__}")
    parts = key.split("/")
    try:
        if len(parts) < 3 or parts[0] != ROOT:
            raise ValueError("does not start with cellguard/<cell>/")
        cell = check_id("cell", parts[1])
        rest = parts[2:]
        match rest:
            case ["joints"]:
                return Key(cell, "joints")
            case ["robot", robot, "distance", shard]:
                return Key(cell, "distance", robot=check_id("robot", robot), shard=check_id("shard", shard))
            case ["robot", robot, "closest"]:
                return Key(cell, "closest", robot=check_id("robot", robot))
            case ["robot", robot, "override"]:
                return Key(cell, "override", robot=check_id("robot", robot))
            case ["robot", robot, "resume"]:
                return Key(cell, "resume", robot=check_id("robot", robot))
            case ["robot", robot, "command"]:
                return Key(cell, "command", robot=check_id("robot", robot))
            case ["obstacle", obstacle, "pose"]:
                return Key(cell, "obstacle_pose", obstacle=check_id("obstacle", obstacle))
            case ["sim", "truth"]:
                return Key(cell, "sim_truth")
            case ["viz", "closest"]:
                return Key(cell, "viz_closest")
            case ["viz", "bodies"]:
                return Key(cell, "viz_bodies")
            case ["viz", "transforms"]:
                return Key(cell, "viz_transforms")
            case ["viz", "log"]:
                return Key(cell, "viz_log")
            case ["alive", service, instance]:
                return Key(cell, "alive", service=check_id("service", service), instance=check_id("instance", instance))
            case ["cell"]:
                return Key(cell, "cell")
        raise ValueError("unknown key layout")
    except (ValueError, ProtocolError) as exc:
        raise ProtocolError(f"unrecognised key {key!r}: {exc}") from None


def build(k: Key) -> str:
    """Inverse of parse."""
    match k.kind:
        case "joints":
            return joints(k.cell)
        case "distance":
            return distance(k.cell, k.robot, k.shard)
        case "closest":
            return closest(k.cell, k.robot)
        case "override":
            return override(k.cell, k.robot)
        case "command":
            return command(k.cell, k.robot)
        case "resume":
            return resume(k.cell, k.robot)
        case "obstacle_pose":
            return obstacle_pose(k.cell, k.obstacle)
        case "sim_truth":
            return sim_truth(k.cell)
        case "viz_closest":
            return viz_closest(k.cell)
        case "viz_bodies":
            return viz_bodies(k.cell)
        case "viz_transforms":
            return viz_transforms(k.cell)
        case "viz_log":
            return viz_log(k.cell)
        case "alive":
            return alive(k.cell, k.service, k.instance)
        case "cell":
            return cell_description(k.cell)
    raise ProtocolError(f"unknown key kind {k.kind!r}")

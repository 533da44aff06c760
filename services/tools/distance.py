"""`cellguard distance CELL --joints ... [--obstacle ...] [--json]`: exact minimum distances at given joints."""

from __future__ import annotations

import json
import sys

from services.common.cell import CellError, check_joints, load_cell, quat_matrix


class UsageError(ValueError):
    pass


def add_arguments(p) -> None:
    add_pose_arguments(p)
    p.add_argument("--json", action="store_true", help="print JSON")


def add_pose_arguments(p) -> None:
    """CELL, --joints and --obstacle, as `cellguard distance` and `cellguard view` take them."""
    p.add_argument("cell", metavar="CELL", help="cell YAML file")
    p.add_argument("--joints", default="", metavar="'R1=q1,q2,...;R2=...'", help="joint values per robot (rad); robots left out stay at their program's first waypoint")
    p.add_argument("--obstacle", action="append", default=[], metavar="ID=x,y,z[,qx,qy,qz,qw]", help="pose of an obstacle (repeatable)")


def read_poses(args):
    """(cell, {robot: joints given}, [(obstacle, 4x4 given)]) from add_pose_arguments' options; raises CellError or UsageError."""
    cell = load_cell(args.cell)
    return cell, parse_joints(args.joints, cell), [parse_obstacle(o, cell) for o in args.obstacle]


def parse_joints(text: str, cell) -> dict[str, tuple[float, ...]]:
    out: dict[str, tuple[float, ...]] = {}
    for part in filter(None, (s.strip() for s in text.split(";"))):
        rid, eq, values = part.partition("=")
        rid = rid.strip()
        if not eq:
            raise UsageError(f"--joints: {part!r} is not ROBOT=q1,q2,...")
        try:
            robot = cell.robot(rid)
        except KeyError:
            raise UsageError(f"--joints: no robot {rid!r} in cell {cell.name} (robots: {', '.join(r.id for r in cell.robots)})") from None
        if rid in out:
            raise UsageError(f"--joints: robot {rid!r} given twice")
        nums = []
        for i, tok in enumerate(values.split(",")):
            try:
                nums.append(float(tok))
            except ValueError:
                raise UsageError(f"--joints: {rid} value {i + 1} {tok.strip()!r} is not a number") from None
        try:
            out[rid] = check_joints(None, nums, f"--joints {rid}", robot.joints)
        except CellError as exc:
            raise UsageError(str(exc).removeprefix("joints: ")) from None
    return out


def parse_obstacle(text: str, cell):
    oid, eq, values = text.partition("=")
    oid = oid.strip()
    if not eq:
        raise UsageError(f"--obstacle: {text!r} is not ID=x,y,z[,qx,qy,qz,qw]")
    try:
        cell.obstacle(oid)
    except KeyError:
        raise UsageError(f"--obstacle: no obstacle {oid!r} in cell {cell.name}") from None
    try:
        nums = [float(t) for t in values.split(",")]
    except ValueError:
        raise UsageError(f"--obstacle {oid}: values must be numbers, got {values!r}") from None
    if len(nums) not in (3, 7) or not all(abs(x) < 1e6 for x in nums):
        raise UsageError(f"--obstacle {oid}: expected 3 (x,y,z) or 7 (x,y,z,qx,qy,qz,qw) finite numbers, got {len(nums)}")
    quat = nums[3:] if len(nums) == 7 else (0.0, 0.0, 0.0, 1.0)
    try:
        return oid, quat_matrix(nums[:3], quat)
    except ValueError as exc:
        raise UsageError(f"--obstacle {oid}: {exc}") from None


def posed_scene(cell, joints: dict, obstacles, models=None):
    """The engine's scene of ``cell`` with robots at ``joints`` ({robot: q}) and obstacles at ``obstacles`` ((id, 4x4) pairs)."""
    from services.common.engine import Scene

    scene = Scene(cell, models)
    for rid, q in joints.items():
        scene.set_robot(rid, q)
    for oid, T in obstacles:
        scene.set_obstacle(oid, T)
    return scene


def run(args) -> int:
    try:
        cell, joints, poses = read_poses(args)
    except (CellError, UsageError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    scene = posed_scene(cell, joints, poses)
    results = {r.id: scene.query(r.id).as_json() for r in cell.robots}
    if args.json:
        print(json.dumps({"robots": results}, indent=2))
    else:
        horizon = scene.self_horizon
        for rid, r in results.items():
            print(f"{rid}: {r['distance']:.6f} m  {r['link']} -> {r['other']}")
            sp = r["self"]
            own = f"{sp['distance']:.6f} m  {sp['link']} -> {sp['other']}" if sp else f"every pair beyond {horizon:g} m"
            print(f"{rid} own links: {own}")
    return 0

"""`cellguard ros2`: the cell's Zenoh keys as ROS 2 topics in rmw_zenoh's format, on the same session, on one loop."""

from __future__ import annotations

import argparse
import os
import time

from services.common.zenoh_io import add_zenoh_arguments, warn

BATCH = 2000
WAIT_S = 0.05


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.launcher.main import DEFAULT_CELL

    p.add_argument("cell", nargs="?", default=str(DEFAULT_CELL), metavar="CELL",
                   help="cell file (default: cells/two_arm.yaml), or with --cell-from-network the cell's name")
    p.add_argument("--cell-from-network", action="store_true", help="fetch the cell from the cellguard/<cell>/cell queryable")
    p.add_argument("--domain", type=_domain, default=None, metavar="N",
                   help="ROS 2 domain id (default: $ROS_DOMAIN_ID, else 0)")
    add_zenoh_arguments(p)


def _domain(s: str) -> int:
    if not s.isdigit() or int(s) > 232:
        raise argparse.ArgumentTypeError(f"expected a ROS 2 domain id 0..232, got {s!r}")
    return int(s)


def run(args: argparse.Namespace) -> int:
    domain = args.domain
    if domain is None:
        env = os.environ.get("ROS_DOMAIN_ID", "").strip()
        try:
            domain = _domain(env) if env else 0
        except argparse.ArgumentTypeError as exc:
            warn(f"error: ROS_DOMAIN_ID: {exc}")
            return 2
    from services.common.cell import CellError
    from services.common.cellshare import service_cell

    session = None
    try:
        cell, session = service_cell(args)
        from services.ros2.core import Ros2Bridge

        bridge = Ros2Bridge(cell)
    except (CellError, ValueError) as exc:
        warn(f"error: {exc}")
        if session is not None:
            session.close()
        return 2
    import zenoh

    from services.common.service import Service
    from services.common.zenoh_io import instance_id, liveliness_token
    from services.ros2 import rmw_zenoh as rz

    svc = Service("ros2", args, session=session)
    session = svc.session
    zid = str(session.info.zid())
    node = f"cellguard_{rz.ros_name(cell.name)}"
    namespace = "/"
    svc.hold(liveliness_token(session, rz.node_token(domain, zid, 0, namespace, node)))
    cdr = zenoh.Encoding(rz.CDR_ENCODING)
    pubs: dict[str, list] = {}  # topic -> [publisher, gid, next sequence number]
    for i, t in enumerate(bridge.published, start=1):
        h = bridge.type_hash(t.ros_type)
        token = rz.endpoint_token(domain, zid, 0, i, rz.PUBLISHER, namespace, node, t.name, t.ros_type, h)
        svc.hold(liveliness_token(session, token))
        pubs[t.name] = [svc.hold(session.declare_publisher(rz.topic_key(domain, t.name, t.ros_type, h), encoding=cdr)), rz.gid(token), 1]
    count = {"sent": 0, "resumed": 0}
    source = f"cellguard-ros2@{instance_id()}"

    def on_sample(s) -> None:
        for o in bridge.on_sample(str(s.key_expr), s.payload.to_bytes()):
            pub = pubs[o.topic]
            pub[0].put(o.cdr, attachment=rz.attachment(pub[2], o.stamp_ns, pub[1]))
            pub[2] += 1
            count["sent"] += 1

    def on_resume(topic, s) -> None:
        req = bridge.on_resume(topic, s.payload.to_bytes(), time.time_ns(), source)
        if req is not None:
            svc.out.put(*req)
            count["resumed"] += 1

    for expr in bridge.subscriptions():
        svc.subscribe(expr, on_sample)
    for i, t in enumerate(bridge.subscribed, start=len(bridge.published) + 1):
        h = bridge.type_hash(t.ros_type)
        svc.hold(liveliness_token(session, rz.endpoint_token(domain, zid, 0, i, rz.SUBSCRIPTION, namespace, node, t.name,
                                                             t.ros_type, h)))
        svc.subscribe(rz.topic_key(domain, t.name, t.ros_type, h), lambda s, topic=t.name: on_resume(topic, s))
    svc.alive(cell.name)
    svc.ready(f"ros2 bridge ready: domain {domain}, node {namespace}{node}, {len(bridge.published)} topics under {bridge.prefix}")
    svc.run(lambda: svc.take(WAIT_S, BATCH),
            lambda: print(f"ros2 bridge stopped: {count['sent']} messages published, {count['resumed']} resume requests, "
                          f"{bridge.rejected} samples refused", flush=True))
    return 0

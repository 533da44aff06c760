"""rmw_zenoh's wire conventions, as `ros2 topic list` on a machine with rmw_zenoh_cpp reads them.

From rmw_zenoh's design (docs/design.md, liveliness_utils.cpp):

- a topic's samples are on ``<domain>/<topic without its leading slash>/<type>/<type hash>``,
  the type in its DDS form (``sensor_msgs::msg::dds_::JointState_``) and the hash RIHS01 (REP 2011);
- each node and each publisher or subscription holds a liveliness token
  ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP|MS|SS|SC>/<enclave>/<namespace>/<node>``,
  an endpoint's followed by ``/<topic>/<type>/<type hash>/<qos>``, every ``/`` inside a name written
  ``%`` (so the root namespace and an empty enclave are ``%``);
- the QoS is ``reliability:durability:history,depth:deadline s,ns:lifespan s,ns:liveliness,s,ns``,
  a field left empty where it is rmw's default (reliable, volatile, keep last; infinite durations);
- every sample carries an attachment: sequence number (int64 LE, from 1), source timestamp
  (int64 LE, ns) and the publisher's 16-byte GID, length-prefixed (one byte for 16);
- payloads are CDR (little endian, with its 4-byte encapsulation header).
"""

from __future__ import annotations

import hashlib
import re
import struct

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
CDR_ENCODING = "application/cdr"
# rmw's default QoS in a token: reliable, volatile, keep last 10, no deadline, lifespan or lease
DEFAULT_QOS = "::,10:,:,:,,"


def ros_name(text: str) -> str:
    """A cellguard id as a ROS 2 name token: characters ROS refuses become ``_``, a leading digit gets a ``_`` before it."""
    out = re.sub(r"[^A-Za-z0-9_]", "_", text)
    return "_" + out if out[:1].isdigit() else out


def mangle(name: str) -> str:
    return name.replace("/", "%")


def dds_type(ros_type: str) -> str:
    """``sensor_msgs/msg/JointState`` -> ``sensor_msgs::msg::dds_::JointState_``."""
    package, kind, name = ros_type.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def topic_key(domain: int, topic: str, ros_type: str, type_hash: str) -> str:
    return f"{domain}/{topic.strip('/')}/{dds_type(ros_type)}/{type_hash}"


def node_token(domain: int, zid: str, node_id: int, namespace: str, node: str, enclave: str = "") -> str:
    return f"{ADMIN_SPACE}/{domain}/{zid}/{node_id}/{node_id}/{NODE}/{mangle(enclave) or '%'}/{mangle(namespace) or '%'}/{mangle(node)}"


def endpoint_token(domain: int, zid: str, node_id: int, entity_id: int, kind: str, namespace: str, node: str, topic: str,
                   ros_type: str, type_hash: str, qos: str = DEFAULT_QOS, enclave: str = "") -> str:
    return (f"{ADMIN_SPACE}/{domain}/{zid}/{node_id}/{entity_id}/{kind}/{mangle(enclave) or '%'}/{mangle(namespace) or '%'}/"
            f"{mangle(node)}/{mangle(topic)}/{dds_type(ros_type)}/{type_hash}/{qos}")


def gid(token: str) -> bytes:
    """A 16-byte GID for an entity, from its liveliness token (unique as the token is)."""
    return hashlib.sha256(token.encode()).digest()[:16]


def attachment(sequence: int, stamp_ns: int, source_gid: bytes) -> bytes:
    return struct.pack("<qqB", sequence, stamp_ns, len(source_gid)) + source_gid


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, GID) of an attachment; ValueError when it is not one."""
    if len(data) < 17 or len(data) != 17 + data[16]:
        raise ValueError(f"not an rmw_zenoh attachment ({len(data)} bytes)")
    seq, stamp = struct.unpack_from("<qq", data)
    return seq, stamp, bytes(data[17:])

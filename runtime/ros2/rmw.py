"""rmw_zenoh's wire formats: what a ROS 2 node on rmw_zenoh_cpp puts on Zenoh, byte for byte.

Written from rmw_zenoh_cpp's source (ros2/rmw_zenoh: ``liveliness_utils.cpp``,
``rmw_publisher_data.cpp``, ``attachment_helpers.cpp``, ``qos.cpp``, ``type_support_common.cpp``,
``rmw_node_data.cpp``, ``rmw_context_impl_s.cpp``), as of its Jazzy and Rolling branches:

- a topic's data key: ``<domain_id>/<fully qualified name without its outer slashes>/<DDS type
  name>/<type hash>``, e.g. ``0/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13e...``;
  the DDS type name is ``<package>::msg::dds_::<Name>_`` and the type hash ROS 2's RIHS01 hash of
  the type description (rosbags' ``hash_rihs01``, equal to Jazzy's);
- liveliness tokens, one per entity: ``@ros2_lv/<domain_id>/<zid>/<node id>/<entity id>/<kind>/
  <enclave>/<namespace>/<node name>``, and for a publisher (kind ``MP``; a node is ``NN``) also
  ``/<topic>/<type>/<type hash>/<qos>``; every name with ``/`` mangled to ``%`` (the root
  namespace and the default enclave ``/`` become ``%``). The zid is the session's zenoh id as
  zenoh prints it; node and entity ids come from one counter per context, from 0 (the node is
  entity 0 and its publishers 1, 2, ...);
- the QoS part: ``reliability:durability:history,depth:deadline_s,deadline_ns:lifespan_s,
  lifespan_ns:liveliness,lease_s,lease_ns``, each field empty where it equals rmw_zenoh's
  default (KEEP_LAST 42, RELIABLE, VOLATILE, infinite times, AUTOMATIC), the rest as rmw's
  enum numbers: ``::,10:,:,:,,`` is a reliable, volatile, keep-last-10 publisher;
- a publisher's GID: the XXH3-128 of its whole token, its low 64 bits then its high 64 bits,
  each little-endian;
- every sample's attachment, as zenoh-cpp's ``ext::Serializer`` writes it: the sequence number
  (int64 LE, from 1 per publisher), the source timestamp (int64 LE, ns since the epoch), the
  GID as a sequence (its length 16 as one LEB128 byte, then the 16 bytes): 33 bytes;
- the payload: the message in CDR with its 4-byte encapsulation header.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from functools import cache

import xxhash

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER = "NN", "MP"

# rmw's enums (rmw/types.h), as numbers in the QoS part of a token.
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
AUTOMATIC = 1


@dataclass(frozen=True)
class Qos:
    """A publisher's QoS as rmw_zenoh's tokens carry it (times infinite, liveliness automatic)."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 10

    def keyexpr(self) -> str:
        """The QoS part of a liveliness token (``qos_to_keyexpr``: defaults left empty)."""

        def unless(value: int, default: int) -> str:
            return "" if value == default else str(value)

        return (f"{unless(self.reliability, RELIABLE)}:{unless(self.durability, VOLATILE)}:"
                f"{unless(self.history, KEEP_LAST)},{unless(self.depth, 42)}:,:,:,,")


def mangle(name: str) -> str:
    """A name inside a token: every ``/`` becomes ``%``."""
    return name.replace("/", "%")


def dds_type_name(msgtype: str) -> str:
    """``sensor_msgs/msg/JointState`` -> ``sensor_msgs::msg::dds_::JointState_``."""
    package, kind, name = msgtype.split("/")
    return f"{package}::{kind}::dds_::{name}_"


@cache
def type_hash(msgtype: str) -> str:
    """ROS 2's RIHS01 hash of ``msgtype``'s type description, from rosbags' Jazzy types."""
    from runtime.ros2.messages import typestore

    return str(typestore().hash_rihs01(msgtype))


def fully_qualified(namespace: str, topic: str) -> str:
    """A topic name resolved in ``namespace`` (``""`` or ``/``: the root): ``/ns/topic``; an
    absolute ``topic`` stays as it is."""
    if topic.startswith("/"):
        return topic
    return f"{namespace.rstrip('/')}/{topic}"


def topic_key(domain_id: int, topic: str, msgtype: str) -> str:
    """The zenoh key of ``topic`` (fully qualified) for ``msgtype`` in ROS domain ``domain_id``."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(msgtype)}/{type_hash(msgtype)}"


@dataclass(frozen=True)
class Node:
    """A ROS 2 node as rmw_zenoh names it: domain, session zid, id, enclave, namespace, name."""

    domain_id: int
    zid: str
    name: str
    namespace: str = "/"
    node_id: int = 0
    enclave: str = "/"

    def _base(self, entity_id: int, kind: str) -> str:
        namespace = self.namespace or "/"
        return "/".join((ADMIN_SPACE, str(self.domain_id), self.zid, str(self.node_id),
                         str(entity_id), kind, mangle(self.enclave), mangle(namespace),
                         mangle(self.name)))

    def token(self) -> str:
        """The node's own liveliness token (kind ``NN``, entity id = node id)."""
        return self._base(self.node_id, NODE)

    def publisher_token(self, entity_id: int, topic: str, msgtype: str, qos: Qos) -> str:
        """A publisher's liveliness token (kind ``MP``) on the fully qualified ``topic``."""
        return "/".join((self._base(entity_id, PUBLISHER), mangle(topic),
                         mangle(dds_type_name(msgtype)), mangle(type_hash(msgtype)),
                         qos.keyexpr()))


def gid(token: str) -> bytes:
    """An entity's 16-byte GID: XXH3-128 of its token, low then high 64 bits, little-endian."""
    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(16, "little")


_ATTACHMENT = struct.Struct("<qqB16s")


def attachment(sequence: int, source_ns: int, source_gid: bytes) -> bytes:
    """A sample's 33-byte attachment: sequence, source timestamp, the GID as a sequence."""
    return _ATTACHMENT.pack(sequence, source_ns, len(source_gid), source_gid)


def read_attachment(data: bytes) -> tuple[int, int, bytes]:
    """``(sequence, source_ns, gid)`` of an attachment (``ValueError`` if it is not one)."""
    if len(data) != _ATTACHMENT.size:
        raise ValueError(f"an rmw_zenoh attachment is {_ATTACHMENT.size} bytes, got {len(data)}")
    sequence, source_ns, length, source_gid = _ATTACHMENT.unpack(data)
    if length != 16:
        raise ValueError(f"the GID's length byte is {length}, not 16")
    return sequence, source_ns, source_gid


_NOT_IN_A_NAME = re.compile(r"[^A-Za-z0-9_]")


def node_name_for(arm: str) -> str:
    """The default node name of an arm: ``malc_<arm>``, characters ROS refuses made ``_``."""
    name = "malc_" + _NOT_IN_A_NAME.sub("_", arm)
    return re.sub(r"__+", "_", name)

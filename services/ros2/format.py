"""rmw_zenoh's wire format, without ROS: key expressions, type names, liveliness tokens, QoS strings,
publisher GIDs and the 33-byte attachment (ros2/rmw_zenoh ``docs/design.md``,
``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp``, ``attachment_helpers.cpp``, ``qos.cpp``; docs/ros2.md).

Pure functions over strings and bytes: no session, no port, so the tests check them byte for byte.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass

import xxhash

from common.errors import ProtocolError

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
#: ``/`` inside one key chunk of a liveliness token (liveliness_utils.cpp ``SLASH_REPLACEMENT``)
SLASH_REPLACEMENT = "%"
GID_SIZE = 16  # RMW_GID_STORAGE_SIZE since Jazzy ("currently always 16", docs/design.md)
_ATTACHMENT = struct.Struct("<qqB16s")  # seq, source timestamp (ns), GID length, GID
ATTACHMENT_SIZE = _ATTACHMENT.size  # 33

# ROS name rules (design.ros2.org "Topic and Service name mapping"): tokens of letters, digits and
# '_', not starting with a digit, no '__', no trailing '_'.
_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_TYPE = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)/msg/([A-Z][A-Za-z0-9]*)$")


class FormatError(ProtocolError):
    """A name, token or attachment that is not in rmw_zenoh's format; the text says which part."""


# names ----------------------------------------------------------------------------------
def ros_token(text: str) -> str:
    """A graspq name (rig: letters, digits, '_', '-') as one valid ROS name token.

    '-' becomes '_', runs of '_' collapse, a trailing '_' goes, and a leading digit gets 'r' in
    front: ``lab-2`` -> ``lab_2``, ``7`` -> ``r7``.
    """
    out = re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9_]", "_", text)).rstrip("_")
    if not out:
        raise FormatError(f"{text!r} has no letter or digit to make a ROS name from")
    if out[0].isdigit():
        out = "r" + out
    return out


def check_name(name: str, what: str) -> str:
    """An absolute ROS name (``/a/b``); ``/`` alone is the root namespace."""
    if name == "/":
        return name
    if not name.startswith("/") or name.endswith("/"):
        raise FormatError(f"{what}: {name!r} must start with '/' and not end with one")
    for token in name[1:].split("/"):
        if not _TOKEN.match(token) or "__" in token or token.endswith("_"):
            raise FormatError(f"{what}: {token!r} in {name!r} is not a ROS name token (letters, digits, '_')")
    return name


def join(namespace: str, *parts: str) -> str:
    """``/graspq/sim`` + ``hand``, ``joints`` -> ``/graspq/sim/hand/joints``."""
    return "/".join((namespace.rstrip("/"), *parts))


def mangle(name: str) -> str:
    """Every ``/`` as ``%`` (liveliness_utils.cpp ``mangle_name``): ``/graspq/sim`` -> ``%graspq%sim``."""
    return name.replace("/", SLASH_REPLACEMENT)


def dds_type(typename: str) -> str:
    """``sensor_msgs/msg/JointState`` -> ``sensor_msgs::msg::dds_::JointState_``
    (type_support_common.cpp ``_create_type_name``)."""
    match = _TYPE.match(typename)
    if not match:
        raise FormatError(f"type {typename!r}: expected pkg/msg/Type")
    return f"{match.group(1)}::msg::dds_::{match.group(2)}_"


def topic_key(domain: int, topic: str, typename: str, type_hash: str) -> str:
    """The data key ``<domain>/<topic without its outer slashes>/<dds type>/<RIHS01_hash>``
    (liveliness_utils.cpp ``TopicInfo``)."""
    return f"{domain}/{topic.strip('/')}/{dds_type(typename)}/{type_hash}"


# QoS ------------------------------------------------------------------------------------
# rmw/types.h enum values
RELIABILITY = {"reliable": 1, "best_effort": 2}
DURABILITY = {"transient_local": 1, "volatile": 2}
HISTORY = {"keep_last": 1, "keep_all": 2}


@dataclass(frozen=True)
class Qos:
    """The QoS of one entity, as rmw_zenoh writes it in a liveliness token."""

    reliability: str = "reliable"
    durability: str = "volatile"
    history: str = "keep_last"
    depth: int = 10  # what ``create_publisher(topic, 10)`` asks for

    def __post_init__(self) -> None:
        for name, table in (("reliability", RELIABILITY), ("durability", DURABILITY), ("history", HISTORY)):
            if getattr(self, name) not in table:
                raise FormatError(f"qos.{name}: {getattr(self, name)!r} is not one of {sorted(table)}")
        if isinstance(self.depth, bool) or not isinstance(self.depth, int) or self.depth < 0:
            raise FormatError(f"qos.depth: {self.depth!r} must be a whole number >= 0")

    def keyexpr(self) -> str:
        """qos.cpp/liveliness_utils.cpp ``qos_to_keyexpr``: each field written only where it differs
        from rmw_zenoh's default (reliable, volatile, keep_last, depth 42; deadline, lifespan and
        lease infinite, liveliness automatic, which graspq never changes)."""
        rel = "" if self.reliability == "reliable" else str(RELIABILITY[self.reliability])
        dur = "" if self.durability == "volatile" else str(DURABILITY[self.durability])
        hist = "" if self.history == "keep_last" else str(HISTORY[self.history])
        depth = "" if self.depth in (42, 0) else str(self.depth)  # depth 0 is taken as the default 42
        return f"{rel}:{dur}:{hist},{depth}:,:,:,,"


# liveliness tokens ----------------------------------------------------------------------
def node_token(domain: int, zid: str, node_id: int, namespace: str, node: str, enclave: str = "/") -> str:
    """``@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<node>``."""
    return "/".join(
        (ADMIN_SPACE, str(domain), zid, str(node_id), str(node_id), NODE, mangle(enclave), mangle(namespace), node)
    )


def entity_token(
    kind: str,
    domain: int,
    zid: str,
    node_id: int,
    entity_id: int,
    namespace: str,
    node: str,
    topic: str,
    typename: str,
    type_hash: str,
    qos: Qos,
    enclave: str = "/",
) -> str:
    """A publisher (``MP``) or subscription (``MS``) token:
    ``.../<entity id>/<kind>/<enclave>/<namespace>/<node>/<topic>/<dds type>/<hash>/<qos>``."""
    if kind not in (PUBLISHER, SUBSCRIPTION):
        raise FormatError(f"entity kind {kind!r}: expected {PUBLISHER} or {SUBSCRIPTION}")
    parts = (
        ADMIN_SPACE,
        str(domain),
        zid,
        str(node_id),
        str(entity_id),
        kind,
        mangle(enclave),
        mangle(namespace),
        node,
        mangle(topic),
        dds_type(typename),
        type_hash,
        qos.keyexpr(),
    )
    return "/".join(parts)


def gid(token: str) -> bytes:
    """The entity's 16-byte GID: XXH3-128 of its liveliness token, low 64 bits then high 64 bits,
    each little-endian (liveliness_utils.cpp ``Entity::Entity``)."""
    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(GID_SIZE, "little")


# attachment -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Attachment:
    """What rmw_zenoh attaches to every sample; a subscriber drops a sample without it."""

    sequence_number: int
    source_timestamp: int  # ns since the UNIX epoch
    gid: bytes

    def encode(self) -> bytes:
        """8 bytes seq, 8 bytes timestamp (int64, little-endian), 1 byte GID length (16), the GID."""
        if len(self.gid) != GID_SIZE:
            raise FormatError(f"gid: expected {GID_SIZE} bytes, got {len(self.gid)}")
        return _ATTACHMENT.pack(self.sequence_number, self.source_timestamp, GID_SIZE, self.gid)

    @classmethod
    def decode(cls, raw: bytes) -> Attachment:
        if len(raw) != ATTACHMENT_SIZE:
            raise FormatError(f"attachment: expected {ATTACHMENT_SIZE} bytes, got {len(raw)}")
        seq, stamp, size, gid_ = _ATTACHMENT.unpack(raw)
        if size != GID_SIZE:
            raise FormatError(f"attachment: GID length byte is {size}, expected {GID_SIZE}")
        return cls(seq, stamp, gid_)

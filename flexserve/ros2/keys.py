"""rmw_zenoh_cpp's wire names, written by hand because no Python library offers them.

Everything here follows rmw_zenoh's design document (docs/design.md of the ros2/rmw_zenoh
repository) and its ``liveliness_utils`` / ``attachment_helpers`` sources:

* data key of a topic or service: ``<domain_id>/<fully qualified name without the leading '/'>/
  <DDS type name>/<type hash>``, e.g. ``0/chatter/std_msgs::msg::dds_::String_/RIHS01_df66…``;
* liveliness token of a node: ``@ros2_lv/<domain_id>/<session zid>/<node id>/<node id>/NN/
  <enclave>/<namespace>/<node name>``, and of a publisher (``MP``) or service server (``SS``) the
  same with ``<entity id>`` in place of the second node id, then ``/<topic>/<type>/<hash>/<qos>``;
  names are *mangled* (every ``/`` becomes ``%``; an empty enclave or namespace is ``%``);
* QoS string (``qos_to_keyexpr``): ``reliability:durability:history,depth:deadline_s,deadline_ns:
  lifespan_s,lifespan_ns:liveliness,lease_s,lease_ns`` where a value equal to rmw_zenoh's default
  (RELIABLE, VOLATILE, KEEP_LAST, depth 42, infinite durations, AUTOMATIC) is left empty: a default
  publisher of depth 10 is ``::,10:,:,:,,``;
* attachment of every sample and reply: int64 sequence number, int64 source timestamp [ns since the
  epoch], then the 16-byte GID with its length first (one byte, 16), all little-endian: 33 bytes.

The GID is rmw_zenoh's: XXH3-128 of the entity's liveliness key, low then high 64 bits,
little-endian (the ``xxhash`` package's XXH3), so the GID in the attachments is the one ``ros2 topic
info -v`` derives from the token.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

import xxhash

ADMIN_SPACE = "@ros2_lv"  # verbatim chunk: no '*' or '**' matches it
GID_SIZE = 16
_ATTACHMENT = struct.Struct(f"<qqB{GID_SIZE}s")
ATTACHMENT_SIZE = _ATTACHMENT.size


class EntityKind:
    """The entity kinds of a liveliness token."""

    NODE = "NN"
    PUBLISHER = "MP"
    SUBSCRIPTION = "MS"
    SERVICE = "SS"
    CLIENT = "SC"


class Reliability(IntEnum):  # rmw_qos_reliability_policy_e
    RELIABLE = 1
    BEST_EFFORT = 2


class Durability(IntEnum):  # rmw_qos_durability_policy_e
    TRANSIENT_LOCAL = 1
    VOLATILE = 2


class History(IntEnum):  # rmw_qos_history_policy_e
    KEEP_LAST = 1
    KEEP_ALL = 2


#: rmw_zenoh's defaults (its qos.cpp): the values a QoS string leaves empty
_DEFAULT_DEPTH = 42


@dataclass(frozen=True)
class QoS:
    """The QoS a ROS 2 endpoint announces (deadline, lifespan and liveliness lease infinite, liveliness automatic)."""

    depth: int = 10
    reliability: Reliability = Reliability.RELIABLE
    durability: Durability = Durability.VOLATILE
    history: History = History.KEEP_LAST

    def keyexpr(self) -> str:
        """rmw_zenoh's compact form (``qos_to_keyexpr``), e.g. ``::,10:,:,:,,``."""
        reliability = "" if self.reliability == Reliability.RELIABLE else str(int(self.reliability))
        durability = "" if self.durability == Durability.VOLATILE else str(int(self.durability))
        history = "" if self.history == History.KEEP_LAST else str(int(self.history))
        depth = "" if self.depth == _DEFAULT_DEPTH else str(self.depth)
        return f"{reliability}:{durability}:{history},{depth}:,:,:,,"

    @classmethod
    def from_keyexpr(cls, text: str) -> QoS:
        """The reliability, durability, history and depth of a QoS string (ValueError if it is not one)."""
        parts = text.split(":")
        if len(parts) != 6 or "," not in parts[2]:
            raise ValueError(f"QoS {text!r}: not rmw_zenoh's 'reliability:durability:history,depth:...' form")
        history, depth = parts[2].split(",")[:2]
        return cls(depth=int(depth) if depth else _DEFAULT_DEPTH,
                   reliability=Reliability(int(parts[0])) if parts[0] else Reliability.RELIABLE,
                   durability=Durability(int(parts[1])) if parts[1] else Durability.VOLATILE,
                   history=History(int(history)) if history else History.KEEP_LAST)


#: rclcpp's default for topics and services (KEEP_LAST 10, RELIABLE, VOLATILE)
DEFAULT_QOS = QoS()
#: tf2_ros' dynamic broadcaster (/tf): KEEP_LAST 100
TF_QOS = QoS(depth=100)
#: tf2_ros' static broadcaster (/tf_static): KEEP_LAST 1, TRANSIENT_LOCAL (late joiners get the mount)
TF_STATIC_QOS = QoS(depth=1, durability=Durability.TRANSIENT_LOCAL)


def mangle(name: str) -> str:
    """A name as one key chunk: every ``/`` becomes ``%`` (so ``/`` alone is ``%``)."""
    return name.replace("/", "%")


def resolve(namespace: str, node: str, name: str) -> str:
    """Fully qualified name of ``name``: ``~/x`` is private to the node, ``/x`` absolute, ``x`` in the namespace."""
    base = namespace.rstrip("/")
    if name.startswith("~/"):
        return f"{base}/{node}/{name[2:]}"
    if name.startswith("/"):
        return name
    return f"{base}/{name}"


def data_key(domain_id: int, fq_name: str, dds_type: str, type_hash: str) -> str:
    """The key expression a topic's samples (or a service's queries) travel on."""
    return f"{domain_id}/{fq_name.strip('/')}/{dds_type}/{type_hash}"


@dataclass(frozen=True)
class NodeIdentity:
    """What every liveliness token of one node starts with."""

    domain_id: int
    zid: str  # the Zenoh session id as zenoh prints it
    node_id: int
    namespace: str
    name: str
    enclave: str = "/"

    def node_token(self) -> str:
        return (f"{ADMIN_SPACE}/{self.domain_id}/{self.zid}/{self.node_id}/{self.node_id}/{EntityKind.NODE}/"
                f"{mangle(self.enclave)}/{mangle(self.namespace)}/{mangle(self.name)}")

    def entity_token(self, entity_id: int, kind: str, fq_name: str, dds_type: str, type_hash: str, qos: QoS) -> str:
        return (f"{ADMIN_SPACE}/{self.domain_id}/{self.zid}/{self.node_id}/{entity_id}/{kind}/"
                f"{mangle(self.enclave)}/{mangle(self.namespace)}/{mangle(self.name)}/"
                f"{mangle(fq_name)}/{mangle(dds_type)}/{mangle(type_hash)}/{qos.keyexpr()}")


def gid(token: str) -> bytes:
    """The entity's 16-byte GID: XXH3-128 of its liveliness token, as rmw_zenoh computes it."""
    digest = xxhash.xxh3_128(token.encode()).intdigest()  # rmw_zenoh copies the low 64 bits, then the high
    return (digest & (2**64 - 1)).to_bytes(8, "little") + (digest >> 64).to_bytes(8, "little")


def attachment(sequence_number: int, source_timestamp_ns: int, source_gid: bytes) -> bytes:
    """The 33-byte attachment of a sample or a reply."""
    return _ATTACHMENT.pack(sequence_number, source_timestamp_ns, GID_SIZE, source_gid)


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp [ns], GID) of an attachment; ValueError if it is not one."""
    if len(data) != ATTACHMENT_SIZE:
        raise ValueError(f"attachment of {len(data)} bytes: an rmw_zenoh attachment has {ATTACHMENT_SIZE}")
    sequence, stamp, size, source = _ATTACHMENT.unpack(data)
    if size != GID_SIZE:
        raise ValueError(f"attachment GID length {size}: must be {GID_SIZE}")
    return sequence, stamp, source


@dataclass(frozen=True)
class Token:
    """A parsed liveliness token (names demangled); ``topic``, ``dds_type``, ``type_hash``, ``qos`` empty for a node."""

    domain_id: int
    zid: str
    node_id: str
    entity_id: str
    kind: str
    namespace: str
    node: str
    topic: str = ""
    dds_type: str = ""
    type_hash: str = ""
    qos: str = ""

    @classmethod
    def parse(cls, token: str) -> Token:
        """ValueError if ``token`` is not an rmw_zenoh liveliness token."""
        parts = token.split("/")
        if len(parts) not in (9, 13) or parts[0] != ADMIN_SPACE or not parts[1].isdigit():
            raise ValueError(f"{token!r}: not an rmw_zenoh liveliness token (@ros2_lv/<domain>/... with 9 or 13 parts)")
        demangled = [p.replace("%", "/") for p in parts]
        extra = (demangled[9], demangled[10], demangled[11], parts[12]) if len(parts) == 13 else ("", "", "", "")
        return cls(int(parts[1]), parts[2], parts[3], parts[4], parts[5], demangled[7], demangled[8], *extra)

    @property
    def data_key(self) -> str:
        return data_key(self.domain_id, self.topic, self.dds_type, self.type_hash)

    @property
    def type_name(self) -> str:
        """``pkg::msg::dds_::Name_`` → ``pkg/msg/Name``."""
        package, kind, _dds, name = self.dds_type.split("::")
        return f"{package}/{kind}/{name.removesuffix('_')}"

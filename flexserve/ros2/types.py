"""ROS 2 message and service types: definitions, DDS type names and RIHS01 type hashes.

Message definitions, CDR (de)serialisation and the REP 2011 type hash (``RIHS01_<sha256>`` of the
type description in rosidl's JSON form) come from ``rosbags``' type system, with the definitions
of ROS 2 Kilted (unchanged since Iron for every type used here). Services are not in rosbags'
stores, so :func:`service_type_hash` builds the service's type description as rosidl does — the
fields ``request_message``, ``response_message`` and ``event_message`` of the ``_Request``,
``_Response`` and ``_Event`` structures, the event holding ``service_msgs/msg/ServiceEventInfo``
and a bounded sequence (≤ 1) of each — and lets rosbags hash it. One correction: rosbags keeps
``ServiceEventInfo.client_gid`` as ``char[16]`` where rosidl's .msg → IDL step makes ``char`` a
``uint8``, and the hash follows the IDL.
"""

from __future__ import annotations

from functools import cache

from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.base import Nodetype
from rosbags.typesys.store import Typestore

WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
POINT_STAMPED = "geometry_msgs/msg/PointStamped"
VECTOR3_STAMPED = "geometry_msgs/msg/Vector3Stamped"
MARKER = "visualization_msgs/msg/Marker"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
TRIGGER = "std_srvs/srv/Trigger"
_EVENT_INFO = "service_msgs/msg/ServiceEventInfo"


@cache
def typestore() -> Typestore:
    """rosbags' ROS 2 Kilted store plus ``std_srvs/srv/Trigger``'s request and response."""
    store = get_typestore(Stores.ROS2_KILTED)
    store.register({name: definition for name, definition in _trigger_parts().items() if name != TRIGGER})
    return store


def _trigger_parts() -> dict[str, tuple[list, list]]:
    """std_srvs/srv/Trigger: an empty request; ``bool success``, ``string message`` in the response."""
    return _service_parts(TRIGGER, [], [("success", (Nodetype.BASE, ("bool", 0))), ("message", (Nodetype.BASE, ("string", 0)))])


def _service_parts(service: str, request: list, response: list) -> dict[str, tuple[list, list]]:
    def nested(name: str) -> tuple:
        return (Nodetype.NAME, name)

    def at_most_one(name: str) -> tuple:
        return (Nodetype.SEQUENCE, ((Nodetype.NAME, name), 1))

    req, res, event = f"{service}_Request", f"{service}_Response", f"{service}_Event"
    return {
        req: ([], request),
        res: ([], response),
        event: ([], [("info", nested(_EVENT_INFO)), ("request", at_most_one(req)), ("response", at_most_one(res))]),
        service: ([], [("request_message", nested(req)), ("response_message", nested(res)), ("event_message", nested(event))]),
    }


def dds_type_name(type_name: str) -> str:
    """``pkg/msg/Name`` → ``pkg::msg::dds_::Name_`` (a service: ``pkg::srv::dds_::Name_``)."""
    package, kind, name = type_name.split("/")
    return f"{package}::{kind}::dds_::{name}_"


@cache
def type_hash(type_name: str) -> str:
    """RIHS01 hash of a message type (REP 2011)."""
    return typestore().hash_rihs01(type_name)


@cache
def service_type_hash(service: str = TRIGGER) -> str:
    """RIHS01 hash of a service type (REP 2011), from its request, response and event descriptions."""
    if service != TRIGGER:
        raise ValueError(f"service = {service!r}: only {TRIGGER} is defined here")
    full = typestore()
    store = get_typestore(Stores.EMPTY)
    constants, fields = full.fielddefs[_EVENT_INFO]
    uint8_gid = [(name, (Nodetype.ARRAY, ((Nodetype.BASE, ("uint8", 0)), 16))) if name == "client_gid" else (name, d)
                 for name, d in fields]
    time_type = "builtin_interfaces/msg/Time"
    store.register({time_type: full.fielddefs[time_type], _EVENT_INFO: (constants, uint8_gid), **_trigger_parts()})
    return store.hash_rihs01(service)

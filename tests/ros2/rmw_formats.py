"""Test-side, independent of flexserve: REP 2011 type hashes computed from .msg text, rmw_zenoh token parsing.

The hash follows REP 2011 / rosidl_generator_type_description: the type description (the type and
every type it references, sorted by name; field types as type_description_interfaces/FieldType ids;
default values left out) as JSON with Python's default separators, SHA-256, ``RIHS01_`` + hex.
"""

from __future__ import annotations

import hashlib
import json
import re

# type_description_interfaces/msg/FieldType; .msg 'char' is uint8 and 'byte' octet after rosidl's msg -> IDL step
FIELD_TYPE = {"int8": 2, "uint8": 3, "char": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7, "int64": 8, "uint64": 9,
              "float32": 10, "float64": 11, "bool": 15, "byte": 16, "string": 17}
NESTED, ARRAY, BOUNDED_SEQUENCE, SEQUENCE, BOUNDED_STRING = 1, 48, 96, 144, 21

MSG = {
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec",
    "builtin_interfaces/msg/Duration": "int32 sec\nuint32 nanosec",
    "std_msgs/msg/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "std_msgs/msg/String": "string data",
    "std_msgs/msg/ColorRGBA": "float32 r\nfloat32 g\nfloat32 b\nfloat32 a",
    "geometry_msgs/msg/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/msg/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/msg/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "geometry_msgs/msg/Pose": "Point position\nQuaternion orientation",
    "geometry_msgs/msg/Wrench": "Vector3 force\nVector3 torque",
    "geometry_msgs/msg/WrenchStamped": "std_msgs/Header header\nWrench wrench",
    "geometry_msgs/msg/PointStamped": "std_msgs/Header header\nPoint point",
    "geometry_msgs/msg/Vector3Stamped": "std_msgs/Header header\nVector3 vector",
    "geometry_msgs/msg/Transform": "Vector3 translation\nQuaternion rotation",
    "geometry_msgs/msg/TransformStamped": "std_msgs/Header header\nstring child_frame_id\nTransform transform",
    "tf2_msgs/msg/TFMessage": "geometry_msgs/TransformStamped[] transforms",
    "diagnostic_msgs/msg/KeyValue": "string key\nstring value",
    "diagnostic_msgs/msg/DiagnosticStatus": ("byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\nbyte level\nstring name\n"
                                             "string message\nstring hardware_id\nKeyValue[] values"),
    "diagnostic_msgs/msg/DiagnosticArray": "std_msgs/Header header\nDiagnosticStatus[] status",
    "sensor_msgs/msg/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data",
    "visualization_msgs/msg/UVCoordinate": "float32 u\nfloat32 v",
    "visualization_msgs/msg/MeshFile": "string filename\nuint8[] data",
    "visualization_msgs/msg/Marker": (
        "int32 ARROW=0\nint32 LINE_STRIP=4\nstd_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\n"
        "geometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\nbuiltin_interfaces/Duration lifetime\n"
        "bool frame_locked\ngeometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\nstring texture_resource\n"
        "sensor_msgs/CompressedImage texture\nUVCoordinate[] uv_coordinates\nstring text\nstring mesh_resource\n"
        "MeshFile mesh_file\nbool mesh_use_embedded_materials"),
    "service_msgs/msg/ServiceEventInfo": "uint8 event_type\nbuiltin_interfaces/Time stamp\nchar[16] client_gid\nint64 sequence_number",
}
SRV = {"std_srvs/srv/Trigger": ("", "bool success\nstring message"),
       "example_interfaces/srv/AddTwoInts": ("int64 a\nint64 b", "int64 sum")}

_FIELD = re.compile(r"(?P<type>[\w/]+)(?P<string_bound><=\d+)?(?P<array>\[(?P<bound><=)?(?P<size>\d*)\])?\s+(?P<name>\w+)")


def _fields(package: str, text: str) -> list[dict]:
    out = []
    for line in text.splitlines():
        line = line.split("#")[0].strip()
        if not line or re.match(r"\S+\s+\w+\s*=", line):  # empty, or a constant (not in the description)
            continue
        m = _FIELD.match(line)
        base = m["type"]
        nested = ""
        if base in FIELD_TYPE:
            type_id, string_capacity = FIELD_TYPE[base], 0
            if base == "string" and m["string_bound"]:
                type_id, string_capacity = BOUNDED_STRING, int(m["string_bound"][2:])
        else:
            type_id, string_capacity = NESTED, 0
            parts = base.split("/")
            nested = f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else f"{package}/msg/{base}"
        capacity = 0
        if m["array"]:
            if m["bound"]:
                type_id, capacity = type_id + BOUNDED_SEQUENCE, int(m["size"])
            elif m["size"]:
                type_id, capacity = type_id + ARRAY, int(m["size"])
            else:
                type_id += SEQUENCE
        out.append({"name": m["name"], "type": {"type_id": type_id, "capacity": capacity,
                                                "string_capacity": string_capacity, "nested_type_name": nested}})
    return out or [{"name": "structure_needs_at_least_one_member",
                    "type": {"type_id": 3, "capacity": 0, "string_capacity": 0, "nested_type_name": ""}}]


def _descriptions() -> dict[str, list[dict]]:
    out = {name: _fields(name.split("/")[0], text) for name, text in MSG.items()}
    for service, (request, response) in SRV.items():
        package = service.split("/")[0]
        req, res, event = f"{service}_Request", f"{service}_Response", f"{service}_Event"
        out[req], out[res] = _fields(package, request), _fields(package, response)

        def nested(name: str, type_name: str, type_id: int = NESTED, capacity: int = 0) -> dict:
            return {"name": name, "type": {"type_id": type_id, "capacity": capacity, "string_capacity": 0, "nested_type_name": type_name}}

        out[event] = [nested("info", "service_msgs/msg/ServiceEventInfo"), nested("request", req, NESTED + BOUNDED_SEQUENCE, 1),
                      nested("response", res, NESTED + BOUNDED_SEQUENCE, 1)]
        out[service] = [nested("request_message", req), nested("response_message", res), nested("event_message", event)]
    return out


def rihs01(type_name: str) -> str:
    """REP 2011 hash of a message or service type defined in :data:`MSG` / :data:`SRV`."""
    descriptions = _descriptions()
    referenced: dict[str, list[dict]] = {}

    def visit(name: str) -> None:
        for field in descriptions[name]:
            nested = field["type"]["nested_type_name"]
            if nested and nested not in referenced:
                referenced[nested] = descriptions[nested]
                visit(nested)

    visit(type_name)
    document = {"type_description": {"type_name": type_name, "fields": descriptions[type_name]},
                "referenced_type_descriptions": [{"type_name": name, "fields": referenced[name]} for name in sorted(referenced)]}
    return "RIHS01_" + hashlib.sha256(json.dumps(document).encode()).hexdigest()


def parse_token(token: str) -> dict[str, str]:
    """The parts of an rmw_zenoh liveliness token (design.md, "Graph Cache"), names demangled."""
    parts = token.split("/")
    names = ["admin", "domain", "zid", "node_id", "entity_id", "kind", "enclave", "namespace", "node"]
    if len(parts) > 9:
        names += ["topic", "type", "hash", "qos"]
    entry = dict(zip(names, parts))
    for name in ("enclave", "namespace", "node", "topic", "type", "hash"):
        if name in entry:
            entry[name] = entry[name].replace("%", "/")
    return entry

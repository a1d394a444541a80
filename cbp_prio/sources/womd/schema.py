"""The subset of the Waymo Open Motion `Scenario` protobuf schema this package reads, built in Python.

The messages and field numbers are those of the public definitions
(``waymo_open_dataset/protos/scenario.proto`` and ``map.proto``, proto2, package
``waymo.open_dataset``); only the fields listed here are declared. Protobuf keeps the fields it
does not know as unknown fields, so a full WOMD record parses with this schema and the fields read
have the same meaning. The descriptor is built with ``descriptor_pb2`` (no ``protoc`` step, no
generated file); the message classes come from ``message_factory.GetMessageClass``.

Declared (message: field = number):

- ``ObjectState``: center_x = 2, center_y = 3 (double), length = 5, width = 6, heading = 8,
  velocity_x = 9, velocity_y = 10 (float), valid = 11 (bool).
- ``Track``: id = 1 (int32), object_type = 2 (enum ``Track.ObjectType``: 0 unset, 1 vehicle,
  2 pedestrian, 3 cyclist, 4 other), states = 3 (repeated ObjectState).
- ``DynamicMapState``: lane_states = 1 (repeated TrafficSignalLaneState).
- ``RequiredPrediction``: track_index = 1 (int32), difficulty = 2 (enum: 0 none, 1 level 1, 2 level 2).
- ``Scenario``: timestamps_seconds = 1 (repeated double), tracks = 2, objects_of_interest = 4
  (repeated int32), scenario_id = 5 (string), sdc_track_index = 6 (int32), dynamic_map_states = 7,
  map_features = 8, current_time_index = 10 (int32), tracks_to_predict = 11.
- ``TrafficSignalLaneState``: lane = 1 (int64, a MapFeature id), state = 2 (enum ``State``:
  0 unknown, 1 arrow stop, 2 arrow caution, 3 arrow go, 4 stop, 5 caution, 6 go, 7 flashing stop,
  8 flashing caution)).
- ``MapFeature``: id = 1 (int64), lane = 3 (LaneCenter) in the oneof ``feature_data`` (road lines,
  road edges, crosswalks, ... stay unknown fields: the `Scene` has no place for them).
- ``MapPoint``: x = 1, y = 2 (double).
- ``BoundarySegment``: boundary_feature_id = 3 (int64).
- ``LaneCenter``: type = 2 (enum ``LaneType``: 0 undefined, 1 freeway, 2 surface street, 3 bike
  lane), polyline = 8 (repeated MapPoint), left_boundaries = 13, right_boundaries = 14 (repeated
  BoundarySegment; a lane with neither lies in an intersection, per the upstream comment).
"""

from __future__ import annotations

from enum import IntEnum, unique
from functools import cache
from typing import Any, Final

PACKAGE: Final = "waymo.open_dataset"
"""Protobuf package of the WOMD messages."""

_FILE_NAME: Final = "cbp_prio/womd_scenario_subset.proto"

# (name, number, type, label, type_name); type names are relative to the package.
_Field = tuple[str, int, str, str, str]
_MESSAGES: Final[dict[str, list[_Field]]] = {
    "ObjectState": [
        ("center_x", 2, "double", "optional", ""),
        ("center_y", 3, "double", "optional", ""),
        ("length", 5, "float", "optional", ""),
        ("width", 6, "float", "optional", ""),
        ("heading", 8, "float", "optional", ""),
        ("velocity_x", 9, "float", "optional", ""),
        ("velocity_y", 10, "float", "optional", ""),
        ("valid", 11, "bool", "optional", ""),
    ],
    "Track": [
        ("id", 1, "int32", "optional", ""),
        ("object_type", 2, "enum", "optional", "Track.ObjectType"),
        ("states", 3, "message", "repeated", "ObjectState"),
    ],
    "DynamicMapState": [("lane_states", 1, "message", "repeated", "TrafficSignalLaneState")],
    "RequiredPrediction": [
        ("track_index", 1, "int32", "optional", ""),
        ("difficulty", 2, "enum", "optional", "RequiredPrediction.DifficultyLevel"),
    ],
    "Scenario": [
        ("timestamps_seconds", 1, "double", "repeated", ""),
        ("tracks", 2, "message", "repeated", "Track"),
        ("objects_of_interest", 4, "int32", "repeated", ""),
        ("scenario_id", 5, "string", "optional", ""),
        ("sdc_track_index", 6, "int32", "optional", ""),
        ("dynamic_map_states", 7, "message", "repeated", "DynamicMapState"),
        ("map_features", 8, "message", "repeated", "MapFeature"),
        ("current_time_index", 10, "int32", "optional", ""),
        ("tracks_to_predict", 11, "message", "repeated", "RequiredPrediction"),
    ],
    "TrafficSignalLaneState": [
        ("lane", 1, "int64", "optional", ""),
        ("state", 2, "enum", "optional", "TrafficSignalLaneState.State"),
    ],
    "MapFeature": [
        ("id", 1, "int64", "optional", ""),
        ("lane", 3, "message", "optional", "LaneCenter"),
    ],
    "MapPoint": [
        ("x", 1, "double", "optional", ""),
        ("y", 2, "double", "optional", ""),
    ],
    "BoundarySegment": [
        ("boundary_feature_id", 3, "int64", "optional", ""),
    ],
    "LaneCenter": [
        ("type", 2, "enum", "optional", "LaneCenter.LaneType"),
        ("polyline", 8, "message", "repeated", "MapPoint"),
        ("left_boundaries", 13, "message", "repeated", "BoundarySegment"),
        ("right_boundaries", 14, "message", "repeated", "BoundarySegment"),
    ],
}

_ONEOF_FIELDS: Final = {"MapFeature": ("feature_data", ("lane",))}


@unique
class ObjectType(IntEnum):
    """``Track.ObjectType`` (its values are the package's `cbp_prio.config.AgentType`, plus UNSET)."""

    UNSET = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3
    OTHER = 4


@unique
class DifficultyLevel(IntEnum):
    """``RequiredPrediction.DifficultyLevel``."""

    NONE = 0
    LEVEL_1 = 1
    LEVEL_2 = 2


@unique
class SignalState(IntEnum):
    """``TrafficSignalLaneState.State``."""

    UNKNOWN = 0
    ARROW_STOP = 1
    ARROW_CAUTION = 2
    ARROW_GO = 3
    STOP = 4
    CAUTION = 5
    GO = 6
    FLASHING_STOP = 7
    FLASHING_CAUTION = 8


@unique
class LaneType(IntEnum):
    """``LaneCenter.LaneType``."""

    UNDEFINED = 0
    FREEWAY = 1
    SURFACE_STREET = 2
    BIKE_LANE = 3


_ENUMS: Final[dict[str, type[IntEnum]]] = {
    "Track.ObjectType": ObjectType,
    "RequiredPrediction.DifficultyLevel": DifficultyLevel,
    "TrafficSignalLaneState.State": SignalState,
    "LaneCenter.LaneType": LaneType,
}
# the upstream value names (enum values are unique per package scope in proto, hence prefixes)
_ENUM_VALUE_PREFIX: Final = {
    "Track.ObjectType": "TYPE_",
    "RequiredPrediction.DifficultyLevel": "",
    "TrafficSignalLaneState.State": "LANE_STATE_",
    "LaneCenter.LaneType": "TYPE_",
}


def _file_descriptor_proto() -> Any:
    from google.protobuf import descriptor_pb2

    fdp = descriptor_pb2.FileDescriptorProto(name=_FILE_NAME, package=PACKAGE, syntax="proto2")
    fdp_types = descriptor_pb2.FieldDescriptorProto
    messages: dict[str, Any] = {}
    for name, fields in _MESSAGES.items():
        msg = fdp.message_type.add(name=name)
        messages[name] = msg
        oneof = _ONEOF_FIELDS.get(name)
        if oneof is not None:
            msg.oneof_decl.add(name=oneof[0])
        for field_name, number, kind, label, type_name in fields:
            field = msg.field.add(name=field_name, number=number)
            field.type = getattr(fdp_types, f"TYPE_{kind.upper()}")
            field.label = getattr(fdp_types, f"LABEL_{label.upper()}")
            if type_name:
                field.type_name = f".{PACKAGE}.{type_name}"
            if oneof is not None and field_name in oneof[1]:
                field.oneof_index = 0
    for full, enum_cls in _ENUMS.items():
        owner, enum_name = full.split(".")
        enum = messages[owner].enum_type.add(name=enum_name)
        for member in enum_cls:
            enum.value.add(name=_ENUM_VALUE_PREFIX[full] + member.name, number=int(member))
    return fdp


@cache
def message_classes() -> dict[str, Any]:
    """The protobuf message classes of the declared subset, by message name.

    Built once per process in a private descriptor pool (so it never clashes with the official
    ``waymo_open_dataset`` package if that is installed too).

    Returns:
        ``{"Scenario": <class>, "Track": <class>, ...}``; ``Scenario.FromString(data)`` parses a record.
    """
    from google.protobuf import descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    pool.Add(_file_descriptor_proto())
    return {
        name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.{name}"))
        for name in _MESSAGES
    }

"""The mesh's message schemas: what travels on each key, as JSON objects encoded with orjson.

Every payload is one JSON object with ``"type"`` (which message) and ``"v"`` (the schema version,
:data:`SCHEMA_VERSION`). Each message is a frozen dataclass with ``encode() -> bytes`` and
``decode(payload) -> message``; :func:`decode_message` dispatches on ``"type"`` and
:func:`message_to_jsonable` returns the validated JSON object (what ``fusionkit sub`` prints).
Import every name from this package; its modules are the schemas by domain, each module's
docstring giving its wire format (all times int nanoseconds of MESH time, positions metres):

* :mod:`~fusionkit.mesh.messages.wire`: payload framing, the field checks, :class:`MessageError`;
* :mod:`~fusionkit.mesh.messages.sensors`: ``bodies``, ``sensor_info``, ``truth``;
* :mod:`~fusionkit.mesh.messages.ops`: ``clock``, ``stats``;
* :mod:`~fusionkit.mesh.messages.models`: ``rated``, ``model_info``, ``model_status``,
  ``model_swap``;
* :mod:`~fusionkit.mesh.messages.registration`: ``registration``, ``registration_state``,
  ``registration_command``;
* :mod:`~fusionkit.mesh.messages.fusion`: ``fused_user``, ``fused_frame``, ``fuser_config``;
* :mod:`~fusionkit.mesh.messages.markers`: ``markers`` (a sensor's marker candidates),
  ``marker_mask`` (marker-extract's masks);
* :mod:`~fusionkit.mesh.messages.rigid`: ``fused_markers``, ``rigid_body``, ``rigid_command``,
  ``rigid_definitions``;
* :mod:`~fusionkit.mesh.messages.images`: IR + depth image frames, binary (not JSON, so not
  among the types :func:`decode_message` reads).

Precision: to keep payloads small, positions (body, truth and fused) are rounded on encode to 4
decimals (0.1 mm), quaternion components to 5 decimals (1e-5) and predicted errors to 2 (0.01 cm);
a registration's transform to 9 decimals (rotation quaternion) and 6 decimals (translation,
1 µm); every other number is exact. A decoded message therefore equals the encoded one within
those roundings.

Validation: decoding checks everything before building a message, and encoding checks the same
rules before sending, so a publisher fails at its end rather than every consumer dropping its
frames. Every failure is a :class:`MessageError` whose ``field`` is the dotted path of the first
bad value (``bodies[1].positions[7][2]``), or ``payload`` for the payload as a whole. The rules
common to every message are the wire module's; each domain module adds its limits
(``MAX_*``) and consistency rules. Each orientation is a unit quaternion within
:data:`UNIT_QUATERNION_TOLERANCE` (1e-2, loose enough for the SDK's float32 output and our 1e-5
rounding) **or all zeros**: the Kinect SDK (and NTU RGB+D files) report ``0 0 0 0`` for the end
joints, which have no orientation.

Object fields not listed in a wire format are ignored, so a reader tolerates additions that do
not change the meaning of a version.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

from fusionkit.mesh.messages.fusion import (
    FUSION_APPROACHES,
    FUSION_DATA_MODELS,
    MAX_CONFIG_ARRAY,
    MAX_CONFIG_ENTRIES,
    MAX_USERS,
    FusedFrameMsg,
    FusedUserMsg,
    FuserConfigMsg,
    fused_messages,
)
from fusionkit.mesh.messages.markers import MAX_MARKERS, MarkerFrameMsg, MarkerMaskMsg
from fusionkit.mesh.messages.models import (
    MAX_METRICS_BYTES,
    ModelInfoMsg,
    ModelRef,
    ModelStatusMsg,
    ModelSwapMsg,
    RatedFrameMsg,
)
from fusionkit.mesh.messages.ops import MAX_STATS_ENTRIES, ClockReplyMsg, ServiceStatsMsg
from fusionkit.mesh.messages.registration import (
    MAX_NOTES,
    REGISTRATION_COMMANDS,
    REGISTRATION_SOURCES,
    REGISTRATION_STATUSES,
    TRANSFORM_QUAT_DECIMALS,
    TRANSLATION_DECIMALS,
    USER_MODES,
    Diversity,
    RegistrationCommandMsg,
    RegistrationMsg,
    RegistrationStateMsg,
)
from fusionkit.mesh.messages.rigid import (
    FusedMarkersMsg,
    RigidBodyMsg,
    RigidCommandMsg,
    RigidDefinition,
    RigidDefinitionsMsg,
)
from fusionkit.mesh.messages.sensors import (
    MAX_BODIES,
    MAX_PERSONS,
    POSITION_DECIMALS,
    QUAT_DECIMALS,
    BodyFrameMsg,
    ClockStatus,
    SensorInfoMsg,
    TruthFrameMsg,
)
from fusionkit.mesh.messages.wire import (
    ERROR_DECIMALS,
    MAX_PAYLOAD_BYTES,
    MAX_SENSORS,
    MAX_TEXT_LENGTH,
    SCHEMA_VERSION,
    UNIT_QUATERNION_TOLERANCE,
    MessageError,
    brief,
    load_payload,
    type_of,
)

__all__ = [
    "FUSION_APPROACHES",
    "FUSION_DATA_MODELS",
    "MAX_BODIES",
    "MAX_CONFIG_ARRAY",
    "MAX_CONFIG_ENTRIES",
    "MAX_NOTES",
    "MAX_PAYLOAD_BYTES",
    "MAX_MARKERS",
    "MAX_METRICS_BYTES",
    "MAX_PERSONS",
    "MAX_SENSORS",
    "MAX_STATS_ENTRIES",
    "MAX_TEXT_LENGTH",
    "MAX_USERS",
    "MESSAGE_TYPES",
    "POSITION_DECIMALS",
    "QUAT_DECIMALS",
    "REGISTRATION_COMMANDS",
    "REGISTRATION_SOURCES",
    "REGISTRATION_STATUSES",
    "SCHEMA_VERSION",
    "TRANSFORM_QUAT_DECIMALS",
    "TRANSLATION_DECIMALS",
    "UNIT_QUATERNION_TOLERANCE",
    "USER_MODES",
    "BodyFrameMsg",
    "ClockReplyMsg",
    "ClockStatus",
    "Diversity",
    "ERROR_DECIMALS",
    "fused_messages",
    "FusedFrameMsg",
    "FusedMarkersMsg",
    "FusedUserMsg",
    "FuserConfigMsg",
    "MarkerFrameMsg",
    "MarkerMaskMsg",
    "Message",
    "MessageError",
    "ModelInfoMsg",
    "ModelRef",
    "ModelStatusMsg",
    "ModelSwapMsg",
    "RatedFrameMsg",
    "RegistrationCommandMsg",
    "RegistrationMsg",
    "RegistrationStateMsg",
    "RigidBodyMsg",
    "RigidCommandMsg",
    "RigidDefinition",
    "RigidDefinitionsMsg",
    "SensorInfoMsg",
    "ServiceStatsMsg",
    "TruthFrameMsg",
    "decode_message",
    "message_to_jsonable",
]

Message = (
    BodyFrameMsg
    | SensorInfoMsg
    | TruthFrameMsg
    | ClockReplyMsg
    | ServiceStatsMsg
    | RatedFrameMsg
    | ModelInfoMsg
    | ModelStatusMsg
    | ModelSwapMsg
    | RegistrationMsg
    | RegistrationStateMsg
    | RegistrationCommandMsg
    | FusedUserMsg
    | FusedFrameMsg
    | FuserConfigMsg
    | MarkerFrameMsg
    | MarkerMaskMsg
    | FusedMarkersMsg
    | RigidBodyMsg
    | RigidCommandMsg
    | RigidDefinitionsMsg
)

#: Wire ``"type"`` -> message class.
MESSAGE_TYPES: Mapping[str, type[Message]] = MappingProxyType(
    {
        cls.TYPE: cls
        for cls in (
            BodyFrameMsg,
            SensorInfoMsg,
            TruthFrameMsg,
            ClockReplyMsg,
            ServiceStatsMsg,
            RatedFrameMsg,
            ModelInfoMsg,
            ModelStatusMsg,
            ModelSwapMsg,
            RegistrationMsg,
            RegistrationStateMsg,
            RegistrationCommandMsg,
            FusedUserMsg,
            FusedFrameMsg,
            FuserConfigMsg,
            MarkerFrameMsg,
            MarkerMaskMsg,
            FusedMarkersMsg,
            RigidBodyMsg,
            RigidCommandMsg,
            RigidDefinitionsMsg,
        )
    }
)


def _class_of(d: dict) -> type[Message]:
    t = type_of(d)
    try:
        return MESSAGE_TYPES[t]
    except KeyError:
        known = ", ".join(sorted(MESSAGE_TYPES))
        raise MessageError("type", f"unknown message type {brief(t)}; known: {known}") from None


def decode_message(payload: bytes | bytearray | memoryview) -> Message:
    """Decode any message, dispatching on its ``"type"``; MessageError naming the bad field."""
    d = load_payload(payload)
    return _class_of(d)._from_wire(d)


def message_to_jsonable(payload: bytes | bytearray | memoryview, *, summarise: bool = True) -> dict:
    """The payload's JSON object after full validation (what ``fusionkit sub`` prints).

    summarise: pass it through the message's :meth:`summarise` (large arrays replaced by a
    summary); False returns the object as received.
    """
    d = load_payload(payload)
    cls = _class_of(d)
    cls._from_wire(d)
    return cls.summarise(d) if summarise else d

"""The mesh's key space: every Zenoh key expression FusionKit services publish, query or watch.

All keys live under one prefix (default ``fusionkit``; ``--prefix`` / ``FUSIONKIT_PREFIX``), so two
meshes can share a network without seeing each other. :class:`KeySpace` builds each key from the
ids it contains and parses the ids back out of received keys; :data:`KEY_TABLE` lists every key
with its message, publisher and consumers (the table of the README and of the mesh contract).

Ids (sensor, service, instance, user, leaf) are single key chunks matching :data:`ID_RE`:
1-64 characters of ``A-Z a-z 0-9 _ . -`` starting with a letter or digit. They can never contain
``/``, ``*``, ``$``, ``#`` or ``?``, so a built key is always a valid Zenoh key expression and an id
cannot widen a subscription by accident. Builders also take the single-chunk wildcard ``"*"`` (the
default) to address every id at that place, e.g. ``ks.sensor_bodies()`` ->
``fusionkit/sensors/*/bodies``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import NamedTuple

__all__ = [
    "DEFAULT_PREFIX",
    "ID_RE",
    "ID_RULE",
    "KEY_TABLE",
    "WILDCARD",
    "KeyRow",
    "KeySpace",
    "sensor_of",
    "service_instance_of",
    "validate_id",
]

DEFAULT_PREFIX = "fusionkit"
#: A single-chunk Zenoh wildcard: any one id at that place of the key.
WILDCARD = "*"
#: What a valid id looks like (used with ``fullmatch``: ``$`` would accept a trailing newline).
ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
ID_RULE = "1-64 characters of A-Z a-z 0-9 _ . - starting with a letter or digit"


def validate_id(kind: str, value: str) -> str:
    """Return ``value`` if it is a valid id, else raise ValueError naming ``kind`` and the value.

    kind: what the id is ("sensor", "service", ...), used in the message.
    """
    if not isinstance(value, str) or ID_RE.fullmatch(value) is None:
        raise ValueError(f"{kind}: invalid id {value!r}; an id is {ID_RULE}")
    return value


def _id_or_wildcard(kind: str, value: str) -> str:
    if value == WILDCARD:
        return value
    if not isinstance(value, str) or ID_RE.fullmatch(value) is None:
        raise ValueError(f'{kind}: invalid id {value!r}; an id is {ID_RULE}, or "*" for any')
    return value


@dataclass(frozen=True)
class KeySpace:
    """The key expressions of one mesh, all under ``prefix``.

    prefix: one or more ``/``-separated chunks, each a valid id (e.g. ``"fusionkit"`` or
    ``"lab2/fusionkit"``); no wildcards, no leading or trailing ``/``.

    Every builder takes concrete ids or ``"*"`` and raises ValueError naming the argument for
    anything else.
    """

    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        p = self.prefix
        if not isinstance(p, str) or not p or any(ID_RE.fullmatch(c) is None for c in p.split("/")):
            raise ValueError(
                f"prefix: invalid key prefix {p!r}; a prefix is one or more '/'-separated "
                f"chunks, each {ID_RULE}"
            )

    # -- sensors --------------------------------------------------------------------------------

    def sensor_bodies(self, sensor: str = WILDCARD) -> str:
        """``{p}/sensors/{sensor}/bodies``: a sensor's body frames (BodyFrameMsg stream)."""
        return f"{self.prefix}/sensors/{_id_or_wildcard('sensor', sensor)}/bodies"

    def sensor_info(self, sensor: str = WILDCARD) -> str:
        """``{p}/sensors/{sensor}/info``: a sensor's SensorInfoMsg (queryable)."""
        return f"{self.prefix}/sensors/{_id_or_wildcard('sensor', sensor)}/info"

    def sensor_rated(self, sensor: str = WILDCARD) -> str:
        """``{p}/sensors/{sensor}/rated``: body frames with predicted errors (issue 4)."""
        return f"{self.prefix}/sensors/{_id_or_wildcard('sensor', sensor)}/rated"

    def sensor_markers(self, sensor: str = WILDCARD) -> str:
        """``{p}/sensors/{sensor}/markers``: a sensor's marker candidates (MarkerFrameMsg)."""
        return f"{self.prefix}/sensors/{_id_or_wildcard('sensor', sensor)}/markers"

    def sensor_images(self, sensor: str = WILDCARD) -> str:
        """``{p}/sensors/{sensor}/images``: one exposure's IR + depth images (ImageFrameMsg,
        binary); kept on the capture host by default (docs/markers.md)."""
        return f"{self.prefix}/sensors/{_id_or_wildcard('sensor', sensor)}/images"

    # -- mesh-wide ------------------------------------------------------------------------------

    def markers_debug(self, sensor: str = WILDCARD) -> str:
        """``{p}/markers/debug/{sensor}``: marker-extract's queryable for a sensor's debug
        image (ImageFrameMsg, binary: the thresholded, masked IR image of its last frame)."""
        return f"{self.prefix}/markers/debug/{_id_or_wildcard('sensor', sensor)}"

    def markers_mask(self) -> str:
        """``{p}/markers/mask``: marker-extract's queryable for its automatic masks
        (MarkerMaskMsg: a learn / clear command as the query's payload, each sensor's state as
        the replies)."""
        return f"{self.prefix}/markers/mask"

    def truth_world(self) -> str:
        """``{p}/truth/world``: simulated ground truth (TruthFrameMsg); evaluation only."""
        return f"{self.prefix}/truth/world"

    def clock(self) -> str:
        """``{p}/clock``: the mesh clock's queryable (ClockReplyMsg): mesh-clock, or a fuser
        started without ``--no-clock``; exactly one host per mesh.
        """
        return f"{self.prefix}/clock"

    def stats(self, service: str = WILDCARD, instance: str = WILDCARD) -> str:
        """``{p}/stats/{service}/{instance}``: a service's ServiceStatsMsg (put + queryable)."""
        s = _id_or_wildcard("service", service)
        return f"{self.prefix}/stats/{s}/{_id_or_wildcard('instance', instance)}"

    def alive(self, service: str = WILDCARD, instance: str = WILDCARD) -> str:
        """``{p}/alive/{service}/{instance}``: a service's liveliness token."""
        s = _id_or_wildcard("service", service)
        return f"{self.prefix}/alive/{s}/{_id_or_wildcard('instance', instance)}"

    def registration(self, sensor: str = WILDCARD) -> str:
        """``{p}/registration/{sensor}``: a sensor's sensor2main transform (RegistrationMsg),
        latched and queryable, by the registrar.
        """
        return f"{self.prefix}/registration/{_id_or_wildcard('sensor', sensor)}"

    def registrar_state(self) -> str:
        """``{p}/registrar/state``: every sensor's registration (RegistrationStateMsg), latched
        and queryable.
        """
        return f"{self.prefix}/registrar/state"

    def registrar_command(self) -> str:
        """``{p}/registrar/command``: queryable; the query payload is a RegistrationCommandMsg,
        the reply the RegistrationStateMsg after it (or a reply error naming what is wrong).
        """
        return f"{self.prefix}/registrar/command"

    def fused_frame(self) -> str:
        """``{p}/fused/frame``: the fuser's output at every tick (FusedFrameMsg), queryable."""
        return f"{self.prefix}/fused/frame"

    def fused_user(self, user: str = WILDCARD) -> str:
        """``{p}/fused/users/{user}``: one fused user (FusedUserMsg), latched and queryable.

        user: the fuser's user id as a decimal string (``"3"``), or ``"*"``.
        """
        return f"{self.prefix}/fused/users/{_id_or_wildcard('user', user)}"

    def fuser_candidate(self, epoch: str = WILDCARD, instance: str = WILDCARD) -> str:
        """``{p}/fuser/candidates/{epoch}/{instance}``: a fuser's liveliness token in the
        election of the active fuser (services/fuser/election.py); epoch: its run's start,
        20 decimal digits of mesh ns, so that the keys sort by age."""
        e = _id_or_wildcard("epoch", epoch)
        return f"{self.prefix}/fuser/candidates/{e}/{_id_or_wildcard('instance', instance)}"

    def fused_markers(self) -> str:
        """``{p}/fused/markers``: the fused markers at every tick (FusedMarkersMsg), queryable."""
        return f"{self.prefix}/fused/markers"

    def fused_rigid(self, name: str = WILDCARD) -> str:
        """``{p}/fused/rigid/{name}``: one rigid body's pose (RigidBodyMsg), latched and
        queryable; name: the body's (an id), or ``"*"``."""
        return f"{self.prefix}/fused/rigid/{_id_or_wildcard('name', name)}"

    def rigid_command(self) -> str:
        """``{p}/rigid/command``: queryable (the fuser); the payload a RigidCommandMsg, the
        reply the RigidDefinitionsMsg after it (or a reply error naming what is wrong)."""
        return f"{self.prefix}/rigid/command"

    def rigid_definitions(self) -> str:
        """``{p}/rigid/definitions``: the fuser's rigid-body definitions (RigidDefinitionsMsg),
        latched and queryable."""
        return f"{self.prefix}/rigid/definitions"

    def error_model(self, leaf: str = WILDCARD) -> str:
        """``{p}/models/error/{leaf}``: one of the error model's keys (``*``: all of them)."""
        return f"{self.prefix}/models/error/{_id_or_wildcard('leaf', leaf)}"

    def model_active(self) -> str:
        """``{p}/models/error/active``: queryable, the model being served (ModelInfoMsg)."""
        return self.error_model("active")

    def model_status(self) -> str:
        """``{p}/models/error/status``: latched and queryable outcome of the last swap
        (ModelStatusMsg; before any swap a query answers the model loaded at start).
        """
        return self.error_model("status")

    def model_swap(self) -> str:
        """``{p}/models/error/swap``: serve a model file under models/ (ModelSwapMsg)."""
        return self.error_model("swap")

    def model_upload(self) -> str:
        """``{p}/models/error/upload``: serve the model in this payload (raw ONNX bytes)."""
        return self.error_model("upload")

    def config(self, service: str = WILDCARD) -> str:
        """``{p}/config/{service}``: a service's run-time settings, put to change them and
        queryable for the current ones (the fuser's: FuserConfigMsg, ``config("fuser")``).
        """
        return f"{self.prefix}/config/{_id_or_wildcard('service', service)}"

    # -- parsers --------------------------------------------------------------------------------

    def sensor_of(self, key: str) -> str:
        """The sensor id of any concrete ``{p}/sensors/{sensor}/...`` key; ValueError otherwise."""
        want = f"a sensor key {self.prefix}/sensors/<sensor>/..."
        rest = self._after(key, "sensors", want)
        if len(rest) < 2 or ID_RE.fullmatch(rest[0]) is None or not all(rest[1:]):
            raise ValueError(f"key: {key!r} is not {want}")
        return rest[0]

    def service_instance_of(self, key: str) -> tuple[str, str]:
        """(service, instance) of a concrete ``{p}/alive/...`` or ``{p}/stats/...`` key."""
        want = f"an alive or stats key {self.prefix}/alive|stats/<service>/<instance>"
        kind = (
            "alive" if isinstance(key, str) and key.startswith(f"{self.prefix}/alive/") else "stats"
        )
        rest = self._after(key, kind, want)
        if len(rest) != 2 or any(ID_RE.fullmatch(c) is None for c in rest):
            raise ValueError(f"key: {key!r} is not {want}")
        return rest[0], rest[1]

    def _after(self, key: str, kind: str, want: str) -> list[str]:
        """The chunks of ``key`` after ``{prefix}/{kind}/``; ValueError saying ``want`` if none."""
        if not isinstance(key, str):
            raise ValueError(f"key: expected a str, got {key!r:.60}")
        head = f"{self.prefix}/{kind}/"
        if not key.startswith(head):
            raise ValueError(f"key: {key!r} is not {want}")
        return key[len(head) :].split("/")


def sensor_of(key: str) -> str:
    """The sensor id of a concrete ``<prefix>/sensors/<sensor>/...`` key, whatever the prefix.

    For a prefix that itself holds a ``sensors`` chunk use :meth:`KeySpace.sensor_of`, which
    knows the prefix; this takes the first ``sensors`` chunk after at least one prefix chunk.
    """
    chunks = _chunks(key)
    for i in range(1, len(chunks) - 2):
        if chunks[i] == "sensors":
            if _all_ids(chunks[:i]) and _all_ids(chunks[i + 1 : i + 2]) and all(chunks[i + 2 :]):
                return chunks[i + 1]
            break
    raise ValueError(f"key: {key!r} is not a sensor key <prefix>/sensors/<sensor>/...")


def service_instance_of(key: str) -> tuple[str, str]:
    """(service, instance) of a concrete ``<prefix>/alive|stats/<service>/<instance>`` key,
    whatever the prefix (the last three chunks say it all).
    """
    chunks = _chunks(key)
    kind_ok = len(chunks) >= 4 and chunks[-3] in ("alive", "stats")
    if kind_ok and _all_ids(chunks[:-3]) and _all_ids(chunks[-2:]):
        return chunks[-2], chunks[-1]
    raise ValueError(
        f"key: {key!r} is not an alive or stats key <prefix>/alive|stats/<service>/<instance>"
    )


def _chunks(key: str) -> list[str]:
    if not isinstance(key, str):
        raise ValueError(f"key: expected a str, got {key!r:.60}")
    return key.split("/")


def _all_ids(chunks: list[str]) -> bool:
    return all(ID_RE.fullmatch(c) is not None for c in chunks)


class KeyRow(NamedTuple):
    """One row of the key table.

    template: the key with ``{p}`` for the prefix and ``{name}`` for each id.
    message: the class name in :mod:`fusionkit.mesh.messages`, or None when the key carries no
    message (a liveliness token) or its schema belongs to a later issue.
    publisher: the service that writes it. consumers: who reads it.
    """

    template: str
    message: str | None
    publisher: str
    consumers: tuple[str, ...]


#: Every key of the mesh, in the order of the contract's table.
KEY_TABLE: tuple[KeyRow, ...] = (
    KeyRow(
        "{p}/sensors/{sensor}/bodies",
        "BodyFrameMsg",
        "kinect-capture",
        ("error-predict", "recorders", "fusionkit sub", "exporter"),
    ),
    KeyRow(
        "{p}/sensors/{sensor}/info",
        "SensorInfoMsg",
        "kinect-capture",
        ("fusionkit get", "any program", "exporter"),
    ),
    KeyRow(
        "{p}/sensors/{sensor}/rated",
        "RatedFrameMsg",
        "error-predict",
        ("registrar", "fuser", "exporter"),
    ),
    KeyRow(
        "{p}/sensors/{sensor}/markers",
        "MarkerFrameMsg",
        "marker-extract",
        ("registrar", "fuser", "exporter"),
    ),
    KeyRow("{p}/sensors/{sensor}/images", None, "kinect-capture", ("marker-extract", "exporter")),
    KeyRow("{p}/truth/world", "TruthFrameMsg", "kinect-capture", ("evaluation", "training")),
    KeyRow("{p}/markers/mask", "MarkerMaskMsg", "marker-extract", ("fusionkit get", "operators")),
    KeyRow("{p}/markers/debug/{sensor}", None, "marker-extract", ("debugging tools",)),
    KeyRow(
        "{p}/clock",
        "ClockReplyMsg",
        "mesh-clock or fuser",
        ("kinect-capture", "error-predict", "fuser --no-clock"),
    ),
    KeyRow(
        "{p}/stats/{service}/{instance}",
        "ServiceStatsMsg",
        "every service",
        ("fusionkit ps", "fusionkit get", "monitors", "exporter"),
    ),
    KeyRow("{p}/alive/{service}/{instance}", None, "every service", ("fusionkit ps", "exporter")),
    KeyRow("{p}/registration/{sensor}", "RegistrationMsg", "registrar", ("fuser", "fusionkit CLI")),
    KeyRow(
        "{p}/registrar/state",
        "RegistrationStateMsg",
        "registrar",
        ("fusionkit registration show", "monitors", "exporter"),
    ),
    KeyRow(
        "{p}/registrar/command",
        "RegistrationCommandMsg",
        "registrar",
        ("fusionkit registration reset|set|main|freeze|unfreeze",),
    ),
    KeyRow("{p}/fused/frame", "FusedFrameMsg", "fuser", ("exporter", "user programs")),
    KeyRow("{p}/fused/users/{user}", "FusedUserMsg", "fuser", ("exporter", "user programs")),
    KeyRow("{p}/fuser/candidates/{epoch}/{instance}", None, "fuser", ("the other fusers",)),
    KeyRow("{p}/fused/markers", "FusedMarkersMsg", "fuser", ("exporter", "user programs")),
    KeyRow(
        "{p}/fused/rigid/{name}",
        "RigidBodyMsg",
        "fuser",
        ("exporter", "user programs", "fusionkit rigid define"),
    ),
    KeyRow("{p}/rigid/command", "RigidCommandMsg", "fusionkit rigid define|remove", ("fuser",)),
    KeyRow(
        "{p}/rigid/definitions",
        "RigidDefinitionsMsg",
        "fuser",
        ("fusionkit rigid list", "user programs"),
    ),
    KeyRow(
        "{p}/models/error/active",
        "ModelInfoMsg",
        "error-predict",
        ("fusionkit model show", "exporter"),
    ),
    KeyRow(
        "{p}/models/error/status",
        "ModelStatusMsg",
        "error-predict",
        ("fusionkit model swap", "fusionkit get", "exporter"),
    ),
    KeyRow("{p}/models/error/swap", "ModelSwapMsg", "fusionkit model swap", ("error-predict",)),
    KeyRow("{p}/models/error/upload", None, "fusionkit model swap", ("error-predict",)),
    KeyRow("{p}/config/{service}", "FuserConfigMsg", "fusionkit fuser config", ("fuser",)),
)

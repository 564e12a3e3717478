"""The error model's messages: rated frames, which model serves, and the swap protocol.

``rated`` is the ``bodies`` object with ``"type": "rated"``, ``errors_cm`` (25 numbers >= 0, cm,
rounded to 0.01) in every body and ``model`` (a :class:`ModelRef`); ``model_info``,
``model_status`` and ``model_swap``: see their classes.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Self

import numpy as np
import orjson

from fusionkit.frames import BodyFrame
from fusionkit.mesh.messages import wire
from fusionkit.mesh.messages.sensors import BodyFrameMsg
from fusionkit.mesh.messages.wire import (
    ERROR_DECIMALS,
    MAX_TEXT_LENGTH,
    SCHEMA_VERSION,
    MessageError,
)
from fusionkit.skeleton import JOINT_COUNT

#: A model's metrics object is at most this many bytes of JSON.
MAX_METRICS_BYTES = 64 * 1024
_HEX_RE = re.compile(r"[0-9a-f]{8,64}")


@dataclass(frozen=True)
class ModelRef:
    """Which error model rated a frame: its name, version and content hash (sha256 hex)."""

    name: str
    version: str
    sha256: str

    def _to_wire(self) -> dict:
        return {"name": self.name, "version": self.version, "sha256": self.sha256}

    @classmethod
    def _from_wire(cls, v: Any, field: str) -> Self:
        """From the object ``v`` at ``field`` ("" = the top level of a message)."""
        d = wire.obj(v, field or "payload")
        at = f"{field}." if field else ""
        sha = wire.text(wire.req(d, "sha256", field), f"{at}sha256")
        if _HEX_RE.fullmatch(sha) is None:
            raise MessageError(f"{at}sha256", f"expected hex digits, got {wire.brief(sha)}")
        return cls(
            name=wire.text(wire.req(d, "name", field), f"{at}name"),
            version=wire.text(wire.req(d, "version", field), f"{at}version"),
            sha256=sha,
        )


@dataclass(frozen=True)
class RatedFrameMsg(wire.Wire):
    """A body frame with a predicted error per joint, on ``{p}/sensors/{sensor}/rated``.

    The wire object is the ``bodies`` message's with ``"type": "rated"``, an ``errors_cm``
    array of 25 non-negative numbers (cm, rounded to 0.01) in every body, and ``model``: the
    error model that rated it. errors_cm: (B, 25) float, B = len(frame.bodies).
    t_rated_ns: mesh time at which the rating was published.
    """

    TYPE: ClassVar[str] = "rated"

    frame: BodyFrame
    errors_cm: np.ndarray
    model: ModelRef
    t_sent_ns: int | None = None
    t_rated_ns: int | None = None

    def _to_wire(self) -> dict:
        d = BodyFrameMsg(self.frame, self.t_sent_ns)._to_wire()
        d["type"] = self.TYPE
        e = np.asarray(self.errors_cm, dtype=np.float64)
        if e.shape != (len(self.frame.bodies), JOINT_COUNT):
            raise MessageError(
                "errors_cm",
                f"expected shape ({len(self.frame.bodies)}, {JOINT_COUNT}), got {e.shape}",
            )
        for i, b in enumerate(d["bodies"]):
            b["errors_cm"] = wire.rounded(e[i], ERROR_DECIMALS)
        if not isinstance(self.model, ModelRef):
            raise TypeError(f"model: expected a ModelRef, got {wire.brief(self.model)}")
        d["model"] = self.model._to_wire()
        d["t_rated_ns"] = self.t_rated_ns
        return d

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        inner = BodyFrameMsg._from_wire(d)
        raw = d["bodies"]  # validated as a list of objects by the line above
        errors = np.empty((len(raw), JOINT_COUNT), dtype=np.float64)
        for i, b in enumerate(raw):
            w = f"bodies[{i}].errors_cm"
            e = wire.float_array(wire.req(b, "errors_cm", f"bodies[{i}]"), (JOINT_COUNT,), w)
            if (e < 0).any():
                j = int(np.flatnonzero(e < 0)[0])
                raise MessageError(f"{w}[{j}]", f"must be >= 0, got {e[j]}")
            errors[i] = e
        return cls(
            frame=inner.frame,
            errors_cm=errors,
            model=ModelRef._from_wire(wire.req(d, "model"), "model"),
            t_sent_ns=inner.t_sent_ns,
            t_rated_ns=wire.opt_integer(wire.req(d, "t_rated_ns"), "t_rated_ns"),
        )


def _metrics(v: Any, field: str) -> dict:
    """A JSON object of metrics (numbers, strings, nested objects and arrays), size-bounded."""
    d = wire.obj(v, field)
    if len(orjson.dumps(d)) > MAX_METRICS_BYTES:
        raise MessageError(field, f"larger than {MAX_METRICS_BYTES} bytes")
    return d


@dataclass(frozen=True)
class ModelInfoMsg(wire.Wire):
    """The error model a service is serving, answered on ``{p}/models/error/active``.

    kind: boosting | gamma | linear | state_linear. sha256: hex digest of the ONNX bytes.
    feature_names: the model's input columns in order. metrics: its cross-validated metrics.
    source: where it came from (a path, or ``upload``). t_loaded_ns: mesh time it went live.
    service / instance: who serves it.
    """

    TYPE: ClassVar[str] = "model_info"

    name: str
    kind: str
    version: str
    sha256: str
    feature_names: tuple[str, ...]
    metrics: Mapping[str, Any]
    source: str
    t_loaded_ns: int
    service: str
    instance: str

    def ref(self) -> ModelRef:
        return ModelRef(self.name, self.version, self.sha256)

    def _to_wire(self) -> dict:
        return {
            "type": self.TYPE,
            "v": SCHEMA_VERSION,
            "name": self.name,
            "kind": self.kind,
            "version": self.version,
            "sha256": self.sha256,
            "feature_names": list(self.feature_names),
            "metrics": dict(self.metrics),
            "source": self.source,
            "t_loaded_ns": self.t_loaded_ns,
            "service": self.service,
            "instance": self.instance,
        }

    @classmethod
    def _from_wire(cls, d: dict, at: str = "") -> Self:
        """``at``: the field path when embedded in another message (e.g. ``serving``)."""
        f = f"{at}." if at else ""
        ref = ModelRef._from_wire(d, at)
        names = wire.array(wire.req(d, "feature_names", at), f"{f}feature_names", 64, "names")
        return cls(
            name=ref.name,
            kind=wire.text(wire.req(d, "kind", at), f"{f}kind"),
            version=ref.version,
            sha256=ref.sha256,
            feature_names=tuple(
                wire.text(n, f"{f}feature_names[{i}]") for i, n in enumerate(names)
            ),
            metrics=_metrics(wire.req(d, "metrics", at), f"{f}metrics"),
            source=wire.text(wire.req(d, "source", at), f"{f}source"),
            t_loaded_ns=wire.integer(wire.req(d, "t_loaded_ns", at), f"{f}t_loaded_ns"),
            service=wire.ident(wire.req(d, "service", at), f"{f}service"),
            instance=wire.ident(wire.req(d, "instance", at), f"{f}instance"),
        )


@dataclass(frozen=True)
class ModelStatusMsg(wire.Wire):
    """The outcome of a model swap, on ``{p}/models/error/status`` (latched).

    accepted: True when ``candidate`` went live. message: what happened, in words a user can
    act on (for a refusal: why, e.g. "input width 8, expected 10 features ..."). serving: the
    model serving after the attempt (the old one when refused), or None.
    """

    TYPE: ClassVar[str] = "model_status"

    accepted: bool
    candidate: str
    message: str
    t_ns: int
    serving: ModelInfoMsg | None
    service: str
    instance: str

    def _to_wire(self) -> dict:
        return {
            "type": self.TYPE,
            "v": SCHEMA_VERSION,
            "accepted": self.accepted,
            "candidate": self.candidate,
            "message": self.message[:MAX_TEXT_LENGTH],
            "t_ns": self.t_ns,
            "serving": None if self.serving is None else wire.nested(self.serving._to_wire()),
            "service": self.service,
            "instance": self.instance,
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        accepted = wire.boolean(wire.req(d, "accepted"), "accepted")
        serving = wire.req(d, "serving")
        return cls(
            accepted=accepted,
            candidate=wire.text(wire.req(d, "candidate"), "candidate"),
            message=wire.text(wire.req(d, "message"), "message"),
            t_ns=wire.integer(wire.req(d, "t_ns"), "t_ns"),
            serving=None
            if serving is None
            else ModelInfoMsg._from_wire(wire.obj(serving, "serving"), "serving"),
            service=wire.ident(wire.req(d, "service"), "service"),
            instance=wire.ident(wire.req(d, "instance"), "instance"),
        )


@dataclass(frozen=True)
class ModelSwapMsg(wire.Wire):
    """A request to serve the model file at ``path``, on ``{p}/models/error/swap``.

    path: relative to the service's models directory (``models/`` by default); paths that
    leave it are refused. (A model can also be put as raw ONNX bytes on
    ``{p}/models/error/upload``.)
    """

    TYPE: ClassVar[str] = "model_swap"

    path: str

    def _to_wire(self) -> dict:
        return {"type": self.TYPE, "v": SCHEMA_VERSION, "path": self.path}

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        path = wire.text(wire.req(d, "path"), "path")
        if not path:
            raise MessageError("path", "empty")
        return cls(path)

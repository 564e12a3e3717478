"""The versioned REST API (``/api/v1/...``) and the compatible ``GET /frame``.

Every reply is JSON; an error is ``{"error": "..."}`` with a 4xx status naming what is wrong
(503 while what is asked for has not been heard from the mesh yet). Frames are the v1 model of
:mod:`fusionkit.export.frame_v1`; ``GET /frame`` is the FusionKit skeleton reply (type 32).
"""

from __future__ import annotations

import time
from typing import Any

import orjson
from aiohttp import web

from fusionkit.export.compat import skeletons_reply
from fusionkit.export.frame_v1 import FrameFilter, marker_v1, rigid_body_v1, user_v1
from fusionkit.mesh.bridge import aget
from fusionkit.mesh.messages import (
    MessageError,
    ModelInfoMsg,
    RegistrationStateMsg,
    SensorInfoMsg,
)

from .state import ExporterState

__all__ = ["add_v1_routes", "json_error", "json_reply"]

#: How long a sensor may be silent and still count as delivering frames.
SENSOR_SILENT_S = 2.0
#: Queries the API makes on the mesh wait at most this long.
QUERY_TIMEOUT_S = 1.0


def json_reply(data: Any, status: int = 200) -> web.Response:
    return web.Response(text=_dumps(data), status=status, content_type="application/json")


def json_text(text: str) -> web.Response:
    return web.Response(text=text, content_type="application/json")


def json_error(status: int, message: str) -> web.Response:
    return json_reply({"error": message}, status)


def _dumps(data: Any) -> str:
    return orjson.dumps(data).decode()


def _wire_dict(msg: Any) -> dict[str, Any]:
    """A message as its wire JSON object without ``type`` and ``v``."""
    d = orjson.loads(msg.encode())
    d.pop("type", None)
    d.pop("v", None)
    return d


class _Api:
    def __init__(self, state: ExporterState):
        self.state = state
        self.t_start = time.monotonic()

    def _frame_or_503(self):
        if self.state.frame is None:
            raise _NotYet("no fused frame received yet (is the fuser running?)")
        return self.state.frame

    async def frame(self, request: web.Request) -> web.Response:
        try:
            select = FrameFilter.parse(request.query)
        except ValueError as exc:
            return json_error(400, str(exc))
        f = self._frame_or_503()
        return json_text(
            self.state.encoded(
                f, ("v1", select.key), lambda: _dumps(self.state.frame_v1(f, select))
            )
        )

    async def compat_frame(self, _request: web.Request) -> web.Response:
        f = self.state.frame
        return json_text(self.state.encoded(f, "compat_s", lambda: _dumps(skeletons_reply(f))))

    async def users(self, _request: web.Request) -> web.Response:
        f = self._frame_or_503()
        return json_reply({"t_ns": f.t_ns, "seq": f.seq, "users": [user_v1(u) for u in f.users]})

    async def user(self, request: web.Request) -> web.Response:
        text = request.match_info["user_id"]
        if not text.isdigit() or len(text) > 18:
            return json_error(400, f"user id: a non-negative integer, got {text[:20]!r}")
        f = self._frame_or_503()
        uid = int(text)
        for u in f.users:
            if u.user_id == uid:
                return json_reply({"t_ns": f.t_ns, "seq": f.seq, **user_v1(u)})
        known = ", ".join(str(u.user_id) for u in f.users) or "none"
        return json_error(404, f"user {uid} is not in the current frame (users: {known})")

    async def markers(self, _request: web.Request) -> web.Response:
        f = self._frame_or_503()
        markers = [marker_v1(m) for m in self.state.markers_for(f)]
        return json_reply({"t_ns": f.t_ns, "seq": f.seq, "markers": markers})

    async def rigid_bodies(self, _request: web.Request) -> web.Response:
        f = self._frame_or_503()
        bodies = [rigid_body_v1(b) for b in self.state.rigid_bodies_for(f)]
        return json_reply({"t_ns": f.t_ns, "seq": f.seq, "rigid_bodies": bodies})

    async def registration(self, _request: web.Request) -> web.Response:
        state = self.state.registration_state
        if state is None:  # not latched to us yet: ask once
            for r in await aget(
                self.state.session, self.state.keys.registrar_state(), timeout_s=QUERY_TIMEOUT_S
            ):
                try:
                    state = RegistrationStateMsg.decode(r.payload) if r.ok else None
                except MessageError:
                    self.state.stats.count("decode_errors")
                if state is not None:
                    self.state.on_registration_state(state)
                    break
        if state is None:
            raise _NotYet("no registrar answered (is the registrar running?)")
        return json_reply(_wire_dict(state))

    async def sensors(self, _request: web.Request) -> web.Response:
        infos: dict[str, dict] = {}
        for r in await aget(
            self.state.session, self.state.keys.sensor_info(), timeout_s=QUERY_TIMEOUT_S
        ):
            try:
                msg = SensorInfoMsg.decode(r.payload) if r.ok else None
            except MessageError:
                self.state.stats.count("decode_errors")
                continue
            if msg is not None:
                infos[msg.info.sensor_id] = _wire_dict(msg)
        now = time.monotonic_ns()
        ids = sorted(set(infos) | set(self.state.bodies) | set(self.state.rated))
        out = []
        for sid in ids:
            raw = self.state.rated.get(sid) or self.state.bodies.get(sid)
            age = None if raw is None else (now - raw.t_received_ns) / 1e9
            reg = self.state.registrations.get(sid)
            out.append(
                {
                    "sensor_id": sid,
                    "delivering": age is not None and age < SENSOR_SILENT_S,
                    "last_frame_age_s": None if age is None else round(age, 3),
                    "registration": None if reg is None else reg.status,
                    **infos.get(sid, {"info": None, "clock": None}),
                }
            )
        return json_reply({"sensors": out})

    async def health(self, _request: web.Request) -> web.Response:
        s = self.state
        f = s.frame
        fusers = [m for (svc, _i), m in sorted(s.service_stats.items()) if svc == "fuser"]
        fuser = fusers[0] if fusers else None
        frame = None
        if f is not None:
            frame = {
                "seq": f.seq,
                "users": len(f.users),
                "age_s": round((time.monotonic_ns() - (s.frame_t_received_ns or 0)) / 1e9, 3),
                "rate_hz": f.rate_hz,
                "delay_ms": f.delay_ns / 1e6,
                # the fused frame's age when the fuser published it: delay + fusion time
                "output_age_ms": (f.t_published_ns - f.t_ns) / 1e6,
                "registered": f.registered,
            }
        return json_reply(
            {
                "status": "ok" if f is not None else "waiting for fused frames",
                "uptime_s": round(time.monotonic() - self.t_start, 1),
                "exporter": s.counters(),
                "frame": frame,
                "services": s.alive_services(),
                "fuser": None
                if fuser is None
                else {
                    "instance": fuser.instance,
                    "counters": dict(fuser.counters),
                    "fuse_latency_ms": dict(fuser.latency_ms),
                },
                "error_model": await self._error_model(),
            }
        )

    async def _error_model(self) -> dict[str, Any]:
        """The model error-predict serves (from its latched status, else asked once) and the
        outcome of the last swap."""
        s = self.state
        status = s.model_status
        active = None if status is None or status.serving is None else _wire_dict(status.serving)
        if active is None:
            for r in await aget(s.session, s.keys.model_active(), timeout_s=QUERY_TIMEOUT_S):
                try:
                    active = _wire_dict(ModelInfoMsg.decode(r.payload)) if r.ok else None
                except MessageError:
                    s.stats.count("decode_errors")
                if active is not None:
                    break
        return {"active": active, "status": None if status is None else _wire_dict(status)}


class _NotYet(web.HTTPServiceUnavailable):
    def __init__(self, message: str):
        super().__init__(text=_dumps({"error": message}), content_type="application/json")


def add_v1_routes(app: web.Application, state: ExporterState) -> None:
    """The ``/api/v1`` routes and ``GET /frame``."""
    api = _Api(state)
    app.router.add_get("/frame", api.compat_frame)
    app.router.add_get("/api/v1/frame", api.frame)
    app.router.add_get("/api/v1/users", api.users)
    app.router.add_get("/api/v1/users/{user_id}", api.user)
    app.router.add_get("/api/v1/markers", api.markers)
    app.router.add_get("/api/v1/rigid-bodies", api.rigid_bodies)
    app.router.add_get("/api/v1/registration", api.registration)
    app.router.add_get("/api/v1/sensors", api.sensors)
    app.router.add_get("/api/v1/health", api.health)

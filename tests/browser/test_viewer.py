"""The exporter's live viewer in a real headless Chromium, against a loopback mesh.

A small publisher on a real Zenoh session plays the fuser and the registrar (the scene of
``viewer_scene``: one user, a wand of markers and its rigid body, four sensors); the real
exporter serves the viewer; Chromium loads it from the exporter, and only from it (no CDN).
The page says what it drew in data attributes of ``#viewer-state`` (users, the skeleton's
screen box, markers, rigid bodies, frusta); the screenshot must show the skeleton inside that
box (pixels the users draw, green and red joints among them) and the markers and the wand's
axes, the panel's capture buttons must start and stop a capture, a FusionKit client written in
the page's JavaScript must poll the compatible port, and the page must take up the stream again
when the exporter restarts. ``FUSIONKIT_UPDATE_DOCS=1`` saves the screenshot as
docs/img/viewer.png.
"""

from __future__ import annotations

import asyncio
import glob
import os
import re
import time
import tomllib
from functools import partial
from pathlib import Path

import aiohttp
import cv2
import numpy as np
import pytest

from fusionkit.mesh.bridge import LatchedPublisher
from fusionkit.skeleton import BONES, JOINT_COUNT, JOINT_NAMES, JointType
from fusionkit_services.exporter.http_app import STATIC_DIR
from fusionkit_services.exporter.service import ExporterConfig, main
from tests.browser import viewer_scene as scene
from tests.browser.chromium import Chromium, find_chromium
from tests.integration.meshutil import (
    async_wait_until,
    free_port,
    loopback_pair,
    open_sessions,
    run_service,
)

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
DOCS_IMAGE = REPO / "docs" / "img" / "viewer.png"
#: The 3-D view's background (app.js scene.background).
BACKGROUND = np.array([21, 23, 28])  # RGB
#: "A user is shown within a few seconds": of the first frame reaching the page (measured
#: 0.1 to 2.8 s: software WebGL compiles the joints' shader), and of the page's script starting
#: (measured 2.4 to 9.7 s with a load average of 6 to 14 on 2 cores; the first draw compiles
#: too). docs/exporter.md, "Viewer", has the figures.
SHOWN_WITHIN_S = 5.0
STARTED_WITHIN_S = 20.0


async def _serving(http: aiohttp.ClientSession, url: str) -> None:
    """Wait until the exporter at ``url`` has a fused frame; fails 10 s after its last step
    (no answer -> answering -> a frame), however slowly a loaded machine starts it."""
    step: list[object] = [None]

    async def ready() -> bool:
        try:
            async with http.get(url + "api/v1/health") as r:
                frame = (await r.json()).get("frame") if r.status == 200 else None
        except aiohttp.ClientError as exc:
            step[0] = type(exc).__name__
            return False
        step[0] = (r.status, frame is not None)
        return frame is not None

    await async_wait_until(
        ready, 10.0, 0.05, what="the exporter's first frame", progress=lambda: step[0]
    )


def _state_js(attr: str) -> str:
    return f"document.getElementById('viewer-state').dataset.{attr}"


async def _page_state(page: Chromium) -> dict:
    """#viewer-state's data attributes ({} while the page is still loading)."""
    js = "(e => (e ? {...e.dataset} : {}))(document.getElementById('viewer-state'))"
    return await page.evaluate(js)


def _decode(png: bytes) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    bgr = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert bgr is not None, "the screenshot is not a PNG"
    return bgr[:, :, ::-1]


def _box(rgb: np.ndarray, box: str, margin: int = 12) -> tuple[slice, slice]:
    """The rows and columns of the screen box "x0,y0,x1,y1" (CSS px = device px here),
    widened by ``margin`` px for the joints' radius."""
    x0, y0, x1, y1 = map(int, box.split(","))
    h, w = rgb.shape[:2]
    rows, cols = (
        slice(max(y0 - margin, 0), min(y1 + margin, h)),
        slice(max(x0 - margin, 0), min(x1 + margin, w)),
    )
    assert cols.stop - cols.start > 20 and rows.stop - rows.start > 60, (
        f"the skeleton's screen box {box} is implausibly small"
    )
    return rows, cols


def _green(px: np.ndarray) -> np.ndarray:
    """(N, 3) RGB -> (N,) the low-error colour (hue near 120 deg)."""
    r, g, b = px.T
    return (g > 100) & (r < 0.7 * g) & (b < 0.7 * g)


def _red(px: np.ndarray) -> np.ndarray:
    """The high-error colour (hue near 0 deg; not the converging sensor's orange)."""
    r, g, b = px.T
    return (r > 100) & (g < 0.5 * r) & (b < 0.5 * r)


chromium_missing = pytest.mark.skipif(
    find_chromium() is None,
    reason="chromium is not installed (Debian: apt-get install chromium; .ci/run installs it)",
)


def test_viewer_bones_are_the_skeletons():
    """app.js's hard-coded bone list is fusionkit.skeleton's BONES, by name."""
    js = (STATIC_DIR / "app.js").read_text()
    block = js[js.index("const BONES = [") : js.index("];", js.index("const BONES = ["))]
    pairs = re.findall(r"\['(\w+)', '(\w+)'\]", block)
    assert pairs == [(JOINT_NAMES[a], JOINT_NAMES[b]) for a, b in BONES]


def test_viewer_files_ship_as_package_data():
    """pyproject's package data names every file of the viewer (a wheel holds them; checked once
    by hand in a built wheel's file list), with setuptools' recursive glob."""
    tool = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    root = REPO / tool["package-dir"]["fusionkit_services"]
    shipped = {
        f
        for pattern in tool["package-data"]["fusionkit_services"]
        for f in glob.glob(pattern, root_dir=root, recursive=True)
        if (root / f).is_file()
    }
    files = {p.relative_to(root).as_posix() for p in STATIC_DIR.rglob("*") if p.is_file()}
    assert "exporter/static/vendor/three/LICENSE" in files
    assert files <= shipped, f"not shipped: {sorted(files - shipped)}"


@chromium_missing
@pytest.mark.slow
def test_viewer_in_chromium(tmp_path):
    asyncio.run(_viewer_in_chromium(tmp_path))


async def _viewer_in_chromium(tmp_path: Path) -> None:
    pair = loopback_pair()
    port, compat_port = free_port(), free_port()
    url = f"http://127.0.0.1:{port}/"
    captures = tmp_path / "captures"
    cfg = ExporterConfig(
        http_port=port,
        fusionkit_port=compat_port,
        sensor_ws=False,
        capture_dir=str(captures),
    )
    exporter = partial(main, cfg=cfg)
    async with open_sessions(pair.a) as (session,), aiohttp.ClientSession() as http:
        fuser = scene.FakeFuser(session)
        registrar = LatchedPublisher(session, scene.KEYS.registrar_state())
        registrar.put(scene.registration_state().encode())
        try:
            async with Chromium(tmp_path / "chromium") as page:
                async with run_service("exporter", pair.b, exporter):
                    await _serving(http, url)
                    t0 = time.monotonic()
                    await page.navigate(url)
                    state = await _wait_shown(page)
                    shown_s = time.monotonic() - t0
                    print(f"viewer: user shown {shown_s:.2f} s after navigation; {state}")
                    # page time (ms): app.js running -> first frame received -> user drawn
                    t_app, t_frame, t_user = (
                        int(state[k]) for k in ("tApp", "tFirstFrame", "tFirstUser")
                    )
                    assert t_user - t_frame < SHOWN_WITHIN_S * 1000, (
                        f"the user was drawn {t_user - t_frame} ms after the first frame came"
                    )
                    assert t_user - t_app < STARTED_WITHIN_S * 1000, (
                        f"the user was drawn {t_user - t_app} ms after the viewer started"
                    )
                    assert not [e for e in page.errors if e[0] == "exception"], page.errors
                    assert state["joints"] == str(JOINT_COUNT - 1), "every fused joint drawn"
                    assert "badFrames" not in state, "every frame of the exporter is drawable"
                    await _check_offline(page, url)
                    await _check_screenshot(page, state["bbox"])
                    await _check_capture(page, http, url)
                    assert (captures / CAPTURE / "frames.jsonl").is_file()
                    await _check_compat_client(page, compat_port)
                    seq_before = fuser.seq
                # The exporter is gone: the page says so and reconnects when it is back.
                await async_wait_until(
                    lambda: page.evaluate(f"{_state_js('stream')} !== 'live'"),
                    10.0,
                    what="the page to notice the exporter stopped",
                )
                async with run_service("exporter", pair.b, exporter):
                    # fails 15 s after the page's last step (stream state, a new seq)
                    seen: dict = {}
                    await async_wait_until(
                        lambda: _live_after(page, seq_before, seen),
                        15.0,
                        0.1,
                        what=f"the page to stream again (a frame after seq {seq_before})",
                        progress=lambda: (seen.get("stream"), seen.get("seq")),
                    )
                assert not [e for e in page.errors if e[0] == "exception"], page.errors
        finally:
            registrar.close()
            await fuser.close()


#: The page's milestones: a wait fails only when none is reached for a while.
MILESTONES = (
    "readyState",
    "tApp",
    "tFirstRender",
    "tOpen",
    "stream",
    "tFirstFrame",
    "sensors",
    "markers",
    "rigidBodies",
    "tFirstUser",
)


async def _wait_shown(page: Chromium) -> dict:
    """The page's state once it draws the user, the 3 placed sensors' frusta, the 3 markers
    and the wand's axes; fails after 15 s without a new milestone (however slowly a loaded
    machine loads the page)."""
    seen: dict = {}

    async def shown() -> dict | None:
        state = await _page_state(page)
        seen.update(state, readyState=await page.evaluate("document.readyState"))
        ok = (
            state.get("users") == "1"
            and state.get("sensors") == "3"
            and state.get("markers") == "3"
            and state.get("rigidBodies") == "1"
            and state.get("bbox")
        )
        return state if ok else None

    return await async_wait_until(
        shown,
        15.0,
        0.1,
        what="the viewer to draw 1 user, 3 sensor frusta, 3 markers and 1 rigid body",
        progress=lambda: tuple(seen.get(k) for k in MILESTONES),
    )


async def _live_after(page: Chromium, seq: int, seen: dict) -> bool:
    state = await _page_state(page)
    seen.update(state)
    return state.get("stream") == "live" and int(state.get("seq") or -1) > seq


#: What the page loads besides index.html: all of it from the exporter (no CDN).
PAGE_FILES = (
    "style.css",
    "app.js",
    "vendor/three/three.module.js",
    "vendor/three/three.core.js",
    "vendor/three/addons/controls/OrbitControls.js",
)


async def _check_offline(page: Chromium, url: str) -> None:
    """Every file and request of the page went to the exporter, and the page's files came."""
    loaded = await page.evaluate("performance.getEntriesByType('resource').map(e => e.name)")
    foreign = sorted({r for r in loaded if not r.startswith(url)})
    assert not foreign, f"the viewer loaded from elsewhere than the exporter: {foreign}"
    missing = [f for f in PAGE_FILES if url + f not in loaded]
    assert not missing, f"the viewer did not load {missing} (loaded: {sorted(set(loaded))})"


CAPTURE = "viewer-test"


async def _check_capture(page: Chromium, http: aiohttp.ClientSession, url: str) -> None:
    """The panel's start button starts a capture (the API says it records frames), its stop
    button stops it (the API says finished), and the list shows both states. Each wait fails
    10 s after its last step (the list's text, the capture's frame count)."""
    items: list = [None]
    frames: list = [None]

    async def listed(text: str) -> bool:
        shown = await page.evaluate(
            "[...document.querySelectorAll('#captures li')].map(e => e.textContent)"
        )
        items[0] = tuple(" ".join(i.split()[:2]) for i in shown)  # name and state, no length
        return text in items[0]

    async def manifest() -> dict:
        async with http.get(f"{url}api/v1/captures/{CAPTURE}") as r:
            m = await r.json()
        frames[0] = m.get("frames")
        return m

    async def recorded(n: int) -> bool:
        return ((await manifest()).get("frames") or 0) >= n

    await page.evaluate(
        f"document.getElementById('capture-name').value = '{CAPTURE}';"
        "document.getElementById('capture-start').click()"
    )
    await async_wait_until(
        lambda: listed(f"{CAPTURE} recording"),
        10.0,
        0.1,
        what="the capture listed as recording",
        progress=lambda: items[0],
    )
    await async_wait_until(
        lambda: recorded(10), 10.0, 0.1, what="10 frames in the capture", progress=lambda: frames[0]
    )
    await page.evaluate("document.querySelector('#captures li button').click()")
    await async_wait_until(
        lambda: listed(f"{CAPTURE} finished"),
        10.0,
        0.1,
        what="the capture listed as finished",
        progress=lambda: items[0],
    )
    final = await manifest()
    assert final["state"] == "finished" and final["frames"] >= 10, final
    assert not (await page.evaluate("document.getElementById('capture-error').textContent"))


#: A client of the original FusionKit's protocol, as a browser page would write it: poll "s"
#: and "m" every 30 ms on the fused WebSocket (each request answered before the next), then
#: GET /frame (same origin as the page). Returns what it got.
COMPAT_CLIENT_JS = """
(async (port, polls) => {
  const ws = new WebSocket(`ws://127.0.0.1:${port}/`);
  await new Promise((ok, fail) => { ws.onopen = ok; ws.onerror = () => fail(new Error('ws')); });
  const replies = [];
  const waits = []; // ms from each request to its reply
  let answer = null;
  ws.onmessage = (e) => { replies.push(JSON.parse(e.data)); if (answer) answer(); };
  for (let i = 0; i < polls; i++) {
    const got = new Promise((r) => { answer = r; });
    const t = performance.now();
    ws.send(i % 2 ? 'm' : 's');
    await got;
    waits.push(performance.now() - t);
    await new Promise((r) => setTimeout(r, 30));
  }
  ws.close();
  const rest = await (await fetch('/frame')).json();
  const names = (r) => (r.Skeletons || []).map((s) => Object.keys(s.absoluteRawSkeleton));
  return {
    waits,
    replies: replies.map((r) => ({ type: r.type, names: names(r), markers: r.Markers })),
    rest_type: rest.type, rest_names: names(rest),
    head: rest.Skeletons[0].absoluteRawSkeleton.Head.position,
  };
})
"""


async def _check_compat_client(page: Chromium, port: int, polls: int = 20) -> None:
    """A FusionKit client in the browser gets skeletons with all 25 joint names and the wand's
    markers, one reply per request at its polling rate, and the same skeleton from GET /frame."""
    got = await page.evaluate(f"{COMPAT_CLIENT_JS}({port}, {polls})")
    types = [r["type"] for r in got["replies"]]
    assert types == [32, 4] * (polls // 2), f"one reply per request, in order: {types}"
    for r in got["replies"][::2]:
        assert r["names"] == [list(JOINT_NAMES)], r["names"]
    # markers travel on their own key, after the frame: a reply between the two may have none
    # (the exporter pairs a frame with its tick's markers or the tick before's)
    wand = sorted((scene.user(0, 0).positions[JointType.HandRight] + scene.WAND_OFFSETS).tolist())
    with_markers = [r["markers"] for r in got["replies"][1::2] if r["markers"]]
    assert len(with_markers) >= polls // 4, (
        f"markers in {len(with_markers)} of {polls // 2} replies"
    )
    for markers in with_markers:
        assert sorted(m["Id"] for m in markers) == [4, 5, 6], markers
        got_xyz = sorted([m["Position"][k] for k in "XYZ"] for m in markers)
        assert np.allclose(got_xyz, wand, atol=1e-3), got_xyz
    assert got["rest_type"] == 32 and got["rest_names"] == [list(JOINT_NAMES)]
    head = scene.user(0, 0).positions[JointType.Head]
    assert np.allclose([got["head"][k] for k in "XYZ"], head, atol=1e-3), got["head"]
    waits = np.array(got["waits"])
    print(
        f"viewer: a browser FusionKit client polling s/m every 30 ms: replies after "
        f"{np.median(waits):.1f} ms median, {waits.max():.1f} ms max ({polls} requests)"
    )


async def _drawn_by(page: Chromium, toggle: str, shown: np.ndarray) -> np.ndarray:
    """(H, W) the pixels of the 3-D view that change when the ``toggle`` check box hides its
    layer (``shown``: a screenshot with everything shown, (H, W, 3) int)."""
    next_frame = "new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))"
    await page.evaluate(f"document.getElementById('{toggle}').click()")
    # two animation frames: one drawn without the layer, one to be sure it reached the screen
    await page.evaluate(next_frame)
    hidden = _decode(await page.screenshot()).astype(int)
    await page.evaluate(f"document.getElementById('{toggle}').click()")
    await page.evaluate(next_frame)
    drawn = np.abs(shown - hidden).max(axis=2) > 40
    # ... in the 3-D view: the panel's figures (seq, rates) change between the two shots
    x0, y0, x1, y1 = await page.evaluate(
        "(r => [r.left, r.top, r.right, r.bottom].map(Math.round))"
        "(document.getElementById('panel').getBoundingClientRect())"
    )
    drawn[max(y0, 0) : y1, max(x0, 0) : x1] = False
    return drawn


async def _check_screenshot(page: Chromium, box: str) -> None:
    """The skeleton is drawn inside its screen box: hiding the users changes many pixels
    there and hardly any outside it, and the changed pixels hold green (1.5 cm) and red
    (12 cm) joints. The markers (green and red) and the wand's axes are drawn too."""
    shot: list = [None]

    async def everything_shown() -> bool:  # a screenshot of a frame with markers and the wand
        shot[0] = await page.screenshot()
        state = await _page_state(page)
        return state.get("markers") == "3" and state.get("rigidBodies") == "1"

    await async_wait_until(everything_shown, 10.0, 0.0, what="a frame with the markers shown")
    png = shot[0]
    shown = _decode(png).astype(int)
    assert shown.shape[:2] == (page.height, page.width)

    skeleton = await _drawn_by(page, "show-users", shown)
    rows, cols = _box(shown, box)
    inside = skeleton[rows, cols]
    n_in, n_out = int(inside.sum()), int(skeleton.sum() - inside.sum())
    px = shown[rows, cols][inside]
    green, red = int(_green(px).sum()), int(_red(px).sum())
    background = int((np.abs(shown[rows, cols] - BACKGROUND).max(axis=2) <= 8).sum())
    print(
        f"viewer: box {box}: {n_in} of {inside.size} px drawn by the users ({green} green, "
        f"{red} red), {n_out} outside the box; {background} px background"
    )
    assert n_in > 0.03 * inside.size, f"only {n_in} of {inside.size} px in the box are the users'"
    assert n_out < 0.05 * n_in, f"{n_out} px drawn by the users outside their box ({n_in} in it)"
    assert green > 50, f"too few green (low error) joint px in the box: {green}"
    assert red > 20, f"too few red (high error) joint px in the box: {red}"

    markers = shown[await _drawn_by(page, "show-markers", shown)]
    axes = int((await _drawn_by(page, "show-rigid", shown)).sum())
    m_green, m_red = int(_green(markers).sum()), int(_red(markers).sum())
    print(f"viewer: markers {len(markers)} px ({m_green} green, {m_red} red); wand axes {axes} px")
    assert m_green > 10 and m_red > 3, f"markers: {m_green} green, {m_red} red px"
    assert axes > 20, f"the wand's axes drew {axes} px"
    if os.environ.get("FUSIONKIT_UPDATE_DOCS") == "1":
        DOCS_IMAGE.write_bytes(png)
    elif os.environ.get("FUSIONKIT_VIEWER_SHOT"):  # a look at the page without touching docs
        Path(os.environ["FUSIONKIT_VIEWER_SHOT"]).write_bytes(png)

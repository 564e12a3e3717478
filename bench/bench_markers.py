"""Markers: extraction per 512 x 424 frame, image transport per frame, image generation.

1. **extraction**: ``fusionkit.markers.detect.detect_markers`` (threshold, components, limits,
   weighted centroids, corona, back-projection, size check, error model) on rendered frames
   with 0, 5, 10 and 20 markers, beside the floor measured on the same images in the same run:
   a bare ``cv2.convertScaleAbs`` + ``cv2.threshold`` + ``cv2.connectedComponentsWithStats``.
   Wall time per frame and the thread's CPU time (the machine is shared: CPU time is what a
   frame costs, wall time what it cost in this run's contention).
2. **transport**: an ``ImageFrameMsg`` (IR + depth, 868 kB) encoded, put on a Zenoh publisher,
   received by a subscriber of a second session on loopback and decoded, beside a bare put of
   the same bytes between the same sessions; again with the publisher on
   ``deploy/zenoh/capture-host.json5`` (the access-control rule that keeps images on the host);
   and what zlib (level 1) would make of it.
3. **image generation**: ``MarkerRigSim`` (4 sensors, 2 people, 3 props, strays, a patch)
   producing every sensor's frames at 30 fps: CPU seconds per simulated second (below 1.0: one
   core keeps up in real time) and the wall-clock factor.

``python bench/bench_markers.py [--quick] [--json PATH] [--png PATH]``
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import threading
import time
import zlib

import cv2
import numpy as np
import zenoh
from benchutil import (
    ROOT,
    LoadMeter,
    add_output_args,
    output_paths,
    print_load,
    progress,
    pyplot,
    result_header,
    save_figure,
    stats,
    write_results,
)

from fusionkit.markers.detect import detect_markers
from fusionkit.mesh.messages.images import ImageFrameMsg
from fusionkit.mesh.session import MeshSettings, close_session, open_session
from fusionkit.sim.ir_images import SensorImager
from fusionkit.sim.marker_rig import MarkerRigSim
from fusionkit.sim.rig import default_rig

BLOB_COUNTS = (0, 5, 10, 20)


def _frames(imager: SensorImager, n_markers: int, n_frames: int, rng) -> list:
    """Rendered frames with n_markers markers spread over the view at 1-4 m."""
    out = []
    for _ in range(n_frames):
        z = rng.uniform(1.0, 4.0, n_markers)
        refl = np.column_stack(
            [
                rng.uniform(-0.55, 0.55, n_markers) * z,
                rng.uniform(-0.45, 0.45, n_markers) * z,
                z,
                rng.uniform(0.01, 0.025, n_markers),
            ]
        )
        out.append(imager.render(refl)[:2])
    return out


def _floor(ir: np.ndarray) -> None:
    amp = cv2.convertScaleAbs(ir, alpha=255.0 / 8191)
    _, binary = cv2.threshold(amp, 127, 255, cv2.THRESH_BINARY)
    cv2.connectedComponentsWithStats(binary, connectivity=8)


def bench_extraction(n_frames: int, repeat: int) -> dict:
    sensor = default_rig(4, 1).sensors[0]
    imager = SensorImager(sensor.intrinsics, sensor.cam2world, seed=1)
    rng = np.random.default_rng(0)
    out = {}
    for n in BLOB_COUNTS:
        frames = _frames(imager, n, n_frames, rng)
        wall, cpu, fwall, fcpu, found = [], [], [], [], []
        for _ in range(repeat):
            for ir, depth in frames:
                t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
                _floor(ir)
                t1, c1 = time.perf_counter_ns(), time.thread_time_ns()
                got = detect_markers(ir, depth, sensor.intrinsics)
                t2, c2 = time.perf_counter_ns(), time.thread_time_ns()
                fwall.append(t1 - t0)
                fcpu.append(c1 - c0)
                wall.append(t2 - t1)
                cpu.append(c2 - c1)
                found.append(len(got))
        out[str(n)] = {
            "markers_rendered": n,
            "markers_found_mean": float(np.mean(found)),
            "extract_wall": stats(wall, 1e6, "ms"),
            "extract_cpu": stats(cpu, 1e6, "ms"),
            "floor_wall": stats(fwall, 1e6, "ms"),
            "floor_cpu": stats(fcpu, 1e6, "ms"),
        }
        e, f = out[str(n)]["extract_cpu"], out[str(n)]["floor_cpu"]
        progress(
            f"extract {n:2d} markers: {e['p50_ms']:.2f} ms CPU p50 ({e['p99_ms']:.2f} p99), "
            f"floor {f['p50_ms']:.2f} ms; found {np.mean(found):.1f}"
        )
    return out


PEER = str(ROOT / "deploy" / "zenoh" / "peer.json5")
CAPTURE_HOST = str(ROOT / "deploy" / "zenoh" / "capture-host.json5")
IMAGE_KEY = "fusionkit/sensors/kinect-0/images"


async def _transport(n_frames: int, config: str | None = None) -> dict:
    """Per frame: message vs bare put of the same bytes; ``config``: the publishing session's
    Zenoh config file (deploy/zenoh/peer.json5, capture-host.json5: the same plus the
    access-control rule on the images), None: Zenoh's defaults."""
    sensor = default_rig(4, 1).sensors[0]
    imager = SensorImager(sensor.intrinsics, sensor.cam2world, seed=2)
    ir, depth = imager.render(np.array([[0.1, 0.0, 2.0, 0.02], [-0.3, 0.2, 3.0, 0.015]]))[:2]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    seed = f"tcp/127.0.0.1:{port}"
    a = await open_session(MeshSettings(listen=(seed,), multicast=False, config_file=config))
    b = await open_session(
        MeshSettings(listen=("tcp/127.0.0.1:0",), connect=(seed,), multicast=False)
    )
    try:
        got = threading.Event()
        box: dict = {}

        def on_sample(sample):
            box["payload"] = sample.payload.to_bytes()
            box["t"] = time.perf_counter_ns()
            got.set()

        sub = b.declare_subscriber(IMAGE_KEY, on_sample)
        # BLOCK: every frame is awaited here; the services' stream publishers drop instead
        pub = a.declare_publisher(IMAGE_KEY, congestion_control=zenoh.CongestionControl.BLOCK)
        for _ in range(200):  # wait for the subscription to reach the publisher
            if pub.matching_status.matching:
                break
            await asyncio.sleep(0.02)
        results: dict[str, list[int]] = {"message": [], "bare": [], "encode": [], "decode": []}
        raw = ImageFrameMsg("kinect-0", 0, 0, ir, depth).encode()
        # warm up: matching can be reported a moment before the route carries a frame
        for _ in range(50):
            got.clear()
            pub.put(raw)
            if got.wait(0.1):
                break
        for i in range(n_frames):
            for kind in ("message", "bare"):
                got.clear()
                t0 = time.perf_counter_ns()
                if kind == "message":
                    payload = ImageFrameMsg("kinect-0", i, i, ir, depth).encode()
                    t_enc = time.perf_counter_ns()
                    results["encode"].append(t_enc - t0)
                else:
                    payload = raw
                pub.put(payload)
                if not got.wait(5.0):
                    raise RuntimeError(f"frame {i} ({kind}) was lost on loopback")
                if kind == "message":
                    t_dec = time.perf_counter_ns()
                    ImageFrameMsg.decode(box["payload"])
                    results["decode"].append(time.perf_counter_ns() - t_dec)
                    results[kind].append(time.perf_counter_ns() - t0)
                else:
                    results[kind].append(box["t"] - t0)
        sub.undeclare()
        pub.undeclare()
    finally:
        await close_session(b)
        await close_session(a)
    t0 = time.perf_counter_ns()
    packed = zlib.compress(raw, 1)
    t_zip = time.perf_counter_ns() - t0
    return {
        "payload_bytes": len(raw),
        "message_ms": stats(results["message"], 1e6, "ms"),
        "bare_put_ms": stats(results["bare"], 1e6, "ms"),
        "encode_ms": stats(results["encode"], 1e6, "ms"),
        "decode_ms": stats(results["decode"], 1e6, "ms"),
        "zlib1_bytes": len(packed),
        "zlib1_ms": t_zip / 1e6,
    }


def bench_generation(duration_s: float) -> dict:
    spec = default_rig(4, 2, seed=0)
    sim = MarkerRigSim(spec)
    sim.step(0.5)  # warm-up
    c0, t0 = time.process_time(), time.perf_counter()
    done, frames = 0.0, 0
    while done < duration_s - 1e-9:
        step = min(2.0, duration_s - done)
        chunk = sim.step(step)
        done += step
        frames += sum(len(f) for f in chunk.frames.values())
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    res = {
        "simulated_s": done,
        "frames": frames,
        "cpu_s": cpu,
        "wall_s": wall,
        "cpu_per_sim_s": cpu / done,
        "wall_per_sim_s": wall / done,
        "cpu_ms_per_frame": cpu / frames * 1e3,
    }
    progress(f"generation: {cpu / done:.2f} CPU s per simulated s ({wall / done:.2f} wall)")
    return res


def plot(res: dict, path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ex = res["extraction"]
    n = [int(k) for k in ex]
    ax.plot(n, [ex[k]["extract_cpu"]["p50_ms"] for k in ex], "o-", label="extract (CPU p50)")
    ax.plot(n, [ex[k]["extract_cpu"]["p99_ms"] for k in ex], "o--", label="extract (CPU p99)")
    ax.plot(n, [ex[k]["floor_cpu"]["p50_ms"] for k in ex], "s-", label="threshold + CC floor")
    ax.axhline(3.0, color="grey", lw=0.8, ls=":", label="target 3 ms")
    ax.set_xlabel("markers in the frame")
    ax.set_ylabel("ms per 512 x 424 frame")
    ax.legend(fontsize=8)
    ax.set_title("marker extraction per frame")
    save_figure(fig, path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_output_args(ap, "markers")
    args = ap.parse_args()
    json_path, png_path = output_paths(args, "markers")
    n_frames, repeat = (5, 2) if args.quick else (30, 5)
    with LoadMeter(name="bench") as lm:
        res = result_header("bench_markers.py", "opencv-python-headless", "eclipse-zenoh")
        res["extraction"] = bench_extraction(n_frames, repeat)
        n = 20 if args.quick else 200
        res["transport"] = asyncio.run(_transport(n))
        for name, config in (("peer_json5", PEER), ("capture_host_json5", CAPTURE_HOST)):
            c = res[f"transport_{name}"] = asyncio.run(_transport(n, config))
            progress(
                f"transport with {name}: {c['message_ms']['p50_ms']:.2f} ms p50, bare put "
                f"{c['bare_put_ms']['p50_ms']:.2f} ms"
            )
        t = res["transport"]
        share = t["zlib1_bytes"] / t["payload_bytes"]
        progress(
            f"transport: {t['message_ms']['p50_ms']:.2f} ms p50 per frame, bare put "
            f"{t['bare_put_ms']['p50_ms']:.2f} ms; zlib-1 {share:.2f} of the size in "
            f"{t['zlib1_ms']:.1f} ms"
        )
        res["generation"] = bench_generation(2.0 if args.quick else 10.0)
    res["load"] = lm.result
    write_results(res, json_path, png_path, plot)
    print_load(
        {"loadavg_start": lm.result["loadavg_before"], "loadavg_end": lm.result["loadavg_after"]},
        f"; other processes used {lm.result['other_cores']:.2f} cores",
    )


if __name__ == "__main__":
    main()

"""Fuser core: the cost of one output frame against sensors and people, beside a bare weighted mean.

Run: python bench/bench_fuser.py [--sensors N,N,...] [--people N,N,...] [--frames N]
                                 [--warmup S] [--seed N] [--no-profile] [--quick]
                                 [--json PATH] [--png PATH]

Data (synthetic, generated before anything is timed, one scene per sensors x people):

* people: each a stream of the simulator's ``natural`` motion (``MotionGenerator`` +
  ``forward_kinematics``, a build per person: turning, pointing, waving, bending, walking in
  place) whose floor position is replaced by a place of its own: the people on a circle of
  1.3 m around the room's centre (one person: near the centre), every other one walking a 0.25 m
  loop around its place (0.3 m/s), the others standing (a 5 cm sway). Any two people are at
  least 0.6 m apart at every instant (checked);
* sensors: on a 3 m circle, 1 m high, facing the centre, tilted 7 degrees down; the world is
  kinect-0's camera frame, as in the mesh, and ``Fuser.set_registration`` gets every sensor's
  exact ``sensor2main``;
* frames: every sensor reports every person as a body at 30 fps with its own phase, in its
  camera frame: the true joints moved toward the camera by the Kinect v2 depth bias (the
  fuser corrects it), plus 1.5 cm of noise per axis; every joint tracked; orientations: a
  unit quaternion per joint, in the camera frame; predicted errors 2-10 cm (per sensor, person
  and joint, jittered per frame); a tracking id per sensor and body, the bodies in a
  per-sensor order. Each frame arrives 6 ms (gamma, sd 2 ms) after its capture (capture +
  rating), and the frames are fed to ``add_frame`` in arrival order, interleaved with the
  output ticks at 30 Hz (their own phase), each calling ``fuse(tick - delay_s)``.

Timed (``time.perf_counter_ns``), after --warmup s of simulated time, for --frames output
frames: every ``fuse()``; every ``add_frame`` (per call, and summed per output frame); and the
floor, the bare numpy of one weighted mean over the same arrays, ``(w[..., None] * X).sum(0) /
w.sum(0)[:, None]`` with X (S, P*25, 3) the newest frame of every sensor and w (S, P*25) its
inverse squared errors, timed alternately with ``fuse()`` (which goes first alternates too).
Every timed frame must hold exactly one user per person (asserted: a fuser that lost or split
people would measure something else); the fused joints' mean distance from the truth is
reported beside (the truth at the time the fuser reads the sensors, ``t + sensor_lag_s``).
Two settings, each over the whole grid: the defaults (``FuserSettings()``), and every filter
off (``FuserSettings().updated({"filters": {every switch: False}})``), so the filters' cost
shows. Target: 8 sensors x 6 people, default settings, at most 1 ms per frame (p99; p50 too).

Unless --no-profile, a last untimed pass at 8 x 6 runs ``fuse()`` under cProfile and keeps the
functions with the most cumulative time. The machine load (os.getloadavg, and the CPU other
processes used, from /proc/stat) is recorded: other agents share these 2 cores, so read the
same-run ratios. Progress goes to stderr. --quick: a short smoke run, outputs in the temp dir.

Code: the synthetic scene in ``fuser_scene`` (``bench_latency`` plays it too); the timed run,
the profile, the report and chart here.
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import os
import pstats
import sys
import time
from array import array
from pathlib import Path

import benchutil
import numpy as np
from benchutil import LoadMeter, pct, positive_ints, progress, pyplot, save_figure, stats
from fuser_scene import DELIVERY_MS, ERRORS_CM, FPS, NOISE_M, Scene, fusion_sources, make_scene

from fusionkit.fusion.fuser import Fuser
from fusionkit.fusion.settings import FilterSettings, FuserSettings
from fusionkit.pipeline.schedule import Tick, TickSchedule, fuse_time_ns, in_arrival_order
from fusionkit.skeleton import JOINT_COUNT

SENSORS = (2, 4, 8, 16, 32)
PEOPLE = (1, 3, 6)
FRAMES = 300
WARMUP_S = 1.5
TARGET = (8, 6, 1.0)  # sensors, people, ms per frame (default settings)


# ============================================================================ the run


def all_filters_off() -> FuserSettings:
    off = {f.name: False for f in dataclasses.fields(FilterSettings) if f.type in (bool, "bool")}
    return FuserSettings().updated({"filters": off})


def _stats_us(values_ns) -> dict:
    return stats(values_ns, 1e3, "us")


def _floor(X: np.ndarray, w: np.ndarray) -> np.ndarray:
    return (w[..., None] * X).sum(0) / w.sum(0)[:, None]


def _user_errors_cm(frame, truth: np.ndarray) -> list[float]:
    """Each fused user's mean joint distance (cm) from the nearest true person."""
    out = []
    for u in frame.users:
        d = np.linalg.norm(truth - u.positions[None], axis=-1)  # (P, 25)
        out.append(float(np.nanmean(d, axis=1).min() * 100))
    return out


class _Timed:
    """One fuser of the run and its timings (wall and thread CPU, ns)."""

    def __init__(self, name: str, settings: FuserSettings, scene: Scene):
        self.name, self.settings = name, settings
        self.fuser = Fuser(settings)
        for s in scene.sensors:
            self.fuser.set_registration(s, scene.sensor2main[s])
        self.fuse_wall, self.fuse_cpu = array("q"), array("q")
        self.add_wall, self.add_cpu, self.add_tick = array("q"), array("q"), array("q")
        self.add_since = 0
        self.errors: list[float] = []
        self.contributors: list[float] = []
        self.user_ids: set[int] = set()

    def result(self, floor: dict, floor_wall: np.ndarray, n_people: int) -> dict:
        f = np.frombuffer(self.fuse_wall, np.int64)
        fc = np.frombuffer(self.fuse_cpu, np.int64)
        at = np.frombuffer(self.add_tick, np.int64)
        span_s = len(f) / self.settings.rate_hz
        return {
            "frames": len(f),
            "fuse": _stats_us(f),
            "fuse_cpu": _stats_us(fc),
            "floor": floor["wall"],
            "floor_cpu": floor["cpu"],
            "ratio_p50": float(np.median(f) / np.median(floor_wall)),
            "ratio_p99": float(np.percentile(f, 99) / np.percentile(floor_wall, 99)),
            "add_frame": _stats_us(np.frombuffer(self.add_wall, np.int64)),
            "add_frame_cpu": _stats_us(np.frombuffer(self.add_cpu, np.int64)),
            "add_frame_per_output_frame": _stats_us(at),
            "core_share": float((f.sum() + at.sum()) / 1e9 / span_s),
            "users": n_people,
            "user_ids": len(self.user_ids),
            "error_cm_median": pct(self.errors, 50),
            "error_cm_p99": pct(self.errors, 99),
            "contributors_mean": float(np.mean(self.contributors)),
        }


def run_scene(
    scene: Scene,
    plans: dict[str, FuserSettings],
    n_people: int,
    warmup_s: float,
    frames: int,
    profiler: cProfile.Profile | None = None,
) -> dict[str, dict]:
    """Feed the scene to a fresh Fuser per plan, in lockstep (every frame to each, every tick
    fused by each, beside the floor; the order rotates per frame and per tick, so load
    changes hit all alike); time fuse() and add_frame() (wall and thread CPU) and the floor."""
    runs = [_Timed(name, st, scene) for name, st in plans.items()]
    clock, cpu = time.perf_counter_ns, time.thread_time_ns
    st0 = runs[0].settings
    lag_ns = round(st0.sensor_lag_s * 1e9)
    if any(r.settings.delay_s != st0.delay_s for r in runs):
        raise ValueError("the plans must share delay_s (one tick schedule)")
    t_start = int(scene.ticks[0]) + round(warmup_s * 1e9)
    newest: list[tuple | None] = [None] * len(scene.sensors)
    floor_wall, floor_cpu = array("q"), array("q")
    fi, n_runs = 0, len(runs)
    timed = 0
    # The pipeline's offline driver: each frame as it arrives, each tick on the schedule.
    schedule = TickSchedule(FPS, int(scene.ticks[0]))
    stream = in_arrival_order(schedule, scene.frames, lambda f: f[0], int(scene.ticks[-1]) + 1)
    timing = False
    for item in stream:
        if not isinstance(item, Tick):  # a frame arrives
            _, i, args = item
            for k in range(n_runs):
                r = runs[(fi + k) % n_runs]
                a, ca = clock(), cpu()
                r.fuser.add_frame(*args)
                cb, b = cpu(), clock()
                if timing:
                    r.add_wall.append(b - a)
                    r.add_cpu.append(cb - ca)
                    r.add_since += b - a
            newest[i] = args
            fi += 1
            continue
        tick = item.due_ns
        timing = tick >= t_start
        t_fuse = fuse_time_ns(tick, st0.delay_s)
        if not timing:  # warm-up: fused, not timed (nor profiled)
            for r in runs:
                r.fuser.fuse(t_fuse)
            continue
        X = np.concatenate([f[3] for f in newest if f is not None])
        X = X.reshape(-1, n_people * JOINT_COUNT, 3)
        w = np.concatenate([f[6] for f in newest if f is not None])
        w = w.reshape(-1, n_people * JOINT_COUNT) ** -2.0
        outs = {}
        if profiler is not None:
            for r in runs:
                profiler.enable()
                outs[r.name] = r.fuser.fuse(t_fuse)
                profiler.disable()
        else:
            for k in range(n_runs + 1):
                j = (timed + k) % (n_runs + 1)
                a, ca = clock(), cpu()
                if j == n_runs:
                    _floor(X, w)
                else:
                    outs[runs[j].name] = runs[j].fuser.fuse(t_fuse)
                cb, b = cpu(), clock()
                if j == n_runs:
                    floor_wall.append(b - a)
                    floor_cpu.append(cb - ca)
                else:
                    runs[j].fuse_wall.append(b - a)
                    runs[j].fuse_cpu.append(cb - ca)
        truth = scene.truth_at(t_fuse + lag_ns)
        for r in runs:
            out = outs[r.name]
            r.add_tick.append(r.add_since)
            r.add_since = 0
            if len(out.users) != n_people:
                raise AssertionError(
                    f"{r.name}, {len(scene.sensors)} sensors x {n_people} people: frame "
                    f"{out.seq} at {(tick - int(scene.ticks[0])) / 1e9:.2f} s has "
                    f"{len(out.users)} users (ids {[u.user_id for u in out.users]})"
                )
            r.user_ids.update(u.user_id for u in out.users)
            r.errors.extend(_user_errors_cm(out, truth))
            r.contributors.append(float(np.mean([u.contributors.mean() for u in out.users])))
        timed += 1
        if timed >= frames:
            break
    if timed < frames:
        raise AssertionError(f"the scene gave {timed} timed frames, fewer than {frames}")
    if profiler is not None:
        return {}
    fw = np.frombuffer(floor_wall, np.int64)
    floor = {"wall": _stats_us(fw), "cpu": _stats_us(np.frombuffer(floor_cpu, np.int64))}
    return {r.name: r.result(floor, fw, n_people) for r in runs}


def profile_scene(scene: Scene, n_people: int, warmup_s: float, frames: int, top: int) -> dict:
    prof = cProfile.Profile()
    run_scene(scene, {"default": FuserSettings()}, n_people, warmup_s, frames, profiler=prof)
    st = pstats.Stats(prof)
    st.sort_stats("cumulative")
    total_tt = sum(v[2] for v in st.stats.values())
    fuse_key = next(k for k in st.fcn_list if k[2] == "fuse" and k[0].endswith("fuser.py"))
    fuse_ct = st.stats[fuse_key][3]
    rows = []
    for key in st.fcn_list:
        cc, nc, tt, ct, _ = st.stats[key]
        file, line, name = key
        where = f"{Path(file).parent.name}/{Path(file).name}:{line}" if line else file
        rows.append(
            {
                "function": name,
                "where": where,
                "calls": nc,
                "calls_per_frame": nc / frames,
                "tottime_ms_per_frame": tt / frames * 1e3,
                "cumtime_ms_per_frame": ct / frames * 1e3,
                "cum_share": ct / fuse_ct,
            }
        )
        if len(rows) >= top:
            break
    by_tt = sorted(st.stats.items(), key=lambda kv: -kv[1][2])[:top]
    tottime = [
        {
            "function": k[2],
            "where": f"{Path(k[0]).parent.name}/{Path(k[0]).name}:{k[1]}" if k[1] else k[0],
            "calls_per_frame": v[1] / frames,
            "tottime_ms_per_frame": v[2] / frames * 1e3,
            "tottime_share": v[2] / total_tt,
        }
        for k, v in by_tt
    ]
    return {
        "frames": frames,
        "fuse_ms_per_frame_profiled": fuse_ct / frames * 1e3,
        "function_calls_per_frame": sum(v[1] for v in st.stats.values()) / frames,
        "by_cumulative": rows,
        "by_tottime": tottime,
    }


# ============================================================================ report


def _row_key(s: int, p: int) -> str:
    return f"{s}x{p}"


def print_report(res: dict) -> None:
    c = res["config"]
    print(
        f"Fuser core per output frame: fuse(tick - {c['delay_ms']:g} ms) at {c['rate_hz']:g} Hz, "
        f"every sensor reporting every person at {c['fps']:g} fps (own phase, arrival order), "
        f"{c['frames']} frames after {c['warmup_s']:g} s of warm-up, us:"
    )
    print(
        "  floor = bare (w[..., None] * X).sum(0) / w.sum(0)[:, None] over the same (S, P*25, 3) "
        "arrays, timed alternately; add/out = add_frame summed per output frame; core = "
        "(fuse + add_frame) per simulated second"
    )
    print(
        "  wall = time.perf_counter_ns, CPU = time.thread_time_ns (the same calls: wall - CPU is "
        "time this thread waited for a core); the two settings run in lockstep on the same frames"
    )
    print(
        "                   ------ fuse() wall ------  fuse() CPU  -- floor --  ratio  "
        "add_frame wall  add/out  core  users  err"
    )
    print(
        "  settings  S x P     p50     p99     max     p50    p99    p50   p99  p50 p99 "
        "    p50    p99      p50     %    ids   cm"
    )
    for name, rows in res["runs"].items():
        for key, d in rows.items():
            s, p = key.split("x")
            fu, fc, fl, ad = d["fuse"], d["fuse_cpu"], d["floor"], d["add_frame"]
            print(
                f"  {name:<8} {int(s):>2} x {p:<2} {fu['p50_us']:7.0f} {fu['p99_us']:7.0f} "
                f"{fu['max_us']:7.0f} {fc['p50_us']:7.0f} {fc['p99_us']:6.0f} "
                f"{fl['p50_us']:6.1f} {fl['p99_us']:5.0f} {d['ratio_p50']:4.0f} "
                f"{d['ratio_p99']:3.0f} {ad['p50_us']:7.0f} {ad['p99_us']:6.0f} "
                f"{d['add_frame_per_output_frame']['p50_us']:8.0f} "
                f"{d['core_share'] * 100:5.0f} {d['user_ids']:6d} {d['error_cm_median']:4.1f}"
            )
        print()
    t = res["target"]
    print(
        f"  target: {t['sensors']} sensors x {t['people']} people, default settings, <= "
        f"{t['ms']:g} ms per frame: p50 {t['p50_ms']:.2f} ms, p99 {t['p99_ms']:.2f} ms -> "
        f"{'PASS' if t['pass'] else 'FAIL'}"
        + ("" if t["pass"] else f" (p99 {t['p99_ms'] / t['ms']:.1f} x the target)")
    )
    if "filters_off" in res["runs"] and t["key"] in res["runs"]["filters_off"]:
        off = res["runs"]["filters_off"][t["key"]]["fuse"]
        on = res["runs"]["default"][t["key"]]["fuse"]
        print(
            f"  filters at {t['key']}: default p50 {on['p50_us']:.0f} us vs all off "
            f"{off['p50_us']:.0f} us: the filters cost {(on['p50_us'] - off['p50_us']):.0f} us "
            f"({(1 - off['p50_us'] / on['p50_us']) * 100:.0f} % of the frame)"
        )
    prof = res.get("profile")
    if prof:
        print()
        print(
            f"cProfile of fuse() at {t['key']}, default settings, {prof['frames']} frames "
            f"(profiled {prof['fuse_ms_per_frame_profiled']:.2f} ms per frame, "
            f"{prof['function_calls_per_frame']:.0f} Python function calls per frame), by "
            "cumulative time:"
        )
        print("    cum ms/fr  share   calls/fr   own ms/fr  function")
        for r in prof["by_cumulative"]:
            print(
                f"  {r['cumtime_ms_per_frame']:10.3f} {r['cum_share'] * 100:5.0f} % "
                f"{r['calls_per_frame']:9.1f} {r['tottime_ms_per_frame']:10.3f}  "
                f"{r['function']} ({r['where']})"
            )
        print("  by own time:")
        for r in prof["by_tottime"][:10]:
            print(
                f"  {r['tottime_ms_per_frame']:10.3f} {r['tottime_share'] * 100:5.0f} % "
                f"{r['calls_per_frame']:9.1f}  {r['function']} ({r['where']})"
            )
    ld = res["load"]
    benchutil.print_load(
        ld,
        f"; CPU of other processes during the runs: median {ld['other_cores_median']} cores, "
        f"{ld['other_cores_min']}-{ld['other_cores_max']} (of {os.cpu_count()}); this process "
        f"got {ld['bench_cores_median']} cores (median)",
    )
    if res["fusion_changed_during_run"]:
        print("WARNING: the fusion core's files changed during the run (fusion_sources: at start)")


def plot(res: dict, path: Path) -> None:
    plt = pyplot()

    c = res["config"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), sharey=True)
    colors = {1: "#3182bd", 3: "#31a354", 6: "#e6550d"}
    for ax, q in zip(axes, ("p50", "p99"), strict=True):
        for p in c["people"]:
            color = colors.get(p)
            for name, style, label in (
                ("default", "o-", "fuse(), default"),
                ("filters_off", "s:", "fuse(), filters off"),
            ):
                rows = res["runs"].get(name, {})
                xs = [s for s in c["sensors"] if _row_key(s, p) in rows]
                ys = [rows[_row_key(s, p)]["fuse"][f"{q}_us"] / 1e3 for s in xs]
                if xs:
                    ax.plot(xs, ys, style, color=color, ms=4, label=f"{label}, {p} people")
            rows = res["runs"]["default"]
            xs = [s for s in c["sensors"] if _row_key(s, p) in rows]
            ys = [rows[_row_key(s, p)]["floor"][f"{q}_us"] / 1e3 for s in xs]
            ax.plot(xs, ys, "--", color=color, lw=1, label=f"floor (weighted mean), {p} people")
        s, p, ms = TARGET
        ax.axhline(ms, color="grey", ls="dotted", lw=1)
        ax.plot([s], [ms], "k*", ms=9)
        ax.text(c["sensors"][0], ms, f" target: {s} x {p} <= {ms:g} ms", fontsize=7, va="bottom")
        ax.axhline(1e3 / c["rate_hz"], color="grey", ls="-.", lw=0.8)
        ax.text(c["sensors"][0], 1e3 / c["rate_hz"], " one output period", fontsize=7, va="bottom")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xticks(c["sensors"], [str(s) for s in c["sensors"]])
        ax.set_xlabel("sensors")
        ax.set_title(f"Fuser.fuse() per output frame, {q}", fontsize=9)
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("ms per frame (log)")
    axes[1].legend(fontsize=6, ncol=2)
    fig.suptitle(
        f"FusionKit fuser core, {res['date'][:10]}, load {res['load']['loadavg_start'][0]:.1f}",
        fontsize=9,
    )
    save_figure(fig, path)


def _load_summary(meters: dict) -> dict:
    other = [m["other_cores"] for m in meters.values() if m["other_cores"] is not None]
    ours = [m["bench_cores"] for m in meters.values() if m["bench_cores"] is not None]
    return {
        "other_cores_median": round(float(np.median(other)), 2) if other else None,
        "other_cores_min": round(min(other), 2) if other else None,
        "other_cores_max": round(max(other), 2) if other else None,
        "bench_cores_median": round(float(np.median(ours)), 2) if ours else None,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--sensors", type=positive_ints, help=f"sensor counts ({','.join(map(str, SENSORS))})"
    )
    parser.add_argument(
        "--people", type=positive_ints, help=f"people counts ({','.join(map(str, PEOPLE))})"
    )
    parser.add_argument("--frames", type=int, help=f"timed output frames per run ({FRAMES})")
    parser.add_argument(
        "--warmup", type=float, help=f"simulated seconds before timing ({WARMUP_S})"
    )
    parser.add_argument("--seed", type=int, default=0, help="scene seed (0)")
    parser.add_argument("--no-profile", action="store_true", help="skip the cProfile pass")
    benchutil.add_output_args(parser, "fuser")
    args = parser.parse_args(argv)
    quick = args.quick
    json_path, png_path = benchutil.output_paths(args, "fuser")
    sensors = args.sensors or ((2, 8) if quick else SENSORS)
    people = args.people or ((1, 6) if quick else PEOPLE)
    frames = args.frames or (60 if quick else FRAMES)
    warmup = args.warmup if args.warmup is not None else (1.0 if quick else WARMUP_S)
    seconds = warmup + frames / FPS + 0.5
    plans = {"default": FuserSettings(), "filters_off": all_filters_off()}

    sources = fusion_sources()  # the core this process imported a moment ago
    load_start = os.getloadavg()
    progress(
        f"load average {load_start}; {len(sensors)} x {len(people)} scenes, {seconds:g} s each"
    )
    runs: dict[str, dict] = {name: {} for name in plans}
    meters: dict[str, dict] = {}
    scene_info: dict[str, dict] = {}
    gen_s = 0.0
    profile = None
    for s in sensors:
        for p in people:
            key = _row_key(s, p)
            g0 = time.monotonic()
            scene = make_scene(s, p, seconds, args.seed)
            gen_s += time.monotonic() - g0
            scene_info[key] = {"frames_in": len(scene.frames), "min_apart_m": scene.min_apart_m}
            with LoadMeter() as lm:
                both = run_scene(scene, plans, p, warmup, frames)
            meters[key] = lm.result
            for name, d in both.items():
                runs[name][key] = d
                progress(
                    f"  {name:<11} {s:>2} sensors x {p} people: fuse p50 "
                    f"{d['fuse']['p50_us']:.0f} us p99 {d['fuse']['p99_us']:.0f} us (CPU p50 "
                    f"{d['fuse_cpu']['p50_us']:.0f} us), floor p50 {d['floor']['p50_us']:.1f} us, "
                    f"add_frame p50 {d['add_frame']['p50_us']:.0f} us"
                )
            if (s, p) == TARGET[:2] and not args.no_profile:
                progress(f"  cProfile of fuse() at {key}")
                profile = profile_scene(scene, p, warmup, frames, 15)
            del scene
    load_end = os.getloadavg()
    tkey = _row_key(*TARGET[:2])
    td = runs["default"].get(tkey)
    target = {
        "sensors": TARGET[0],
        "people": TARGET[1],
        "ms": TARGET[2],
        "key": tkey,
        "p50_ms": td["fuse"]["p50_us"] / 1e3 if td else float("nan"),
        "p99_ms": td["fuse"]["p99_us"] / 1e3 if td else float("nan"),
        "pass": bool(td and td["fuse"]["p99_us"] / 1e3 <= TARGET[2]),
        "measured": td is not None,
    }
    d0 = FuserSettings()
    res = {
        **benchutil.result_header("bench_fuser.py", "numpy", "scipy"),
        "fusion_sources": sources,
        "fusion_changed_during_run": fusion_sources() != sources,
        "config": {
            "quick": quick,
            "sensors": list(sensors),
            "people": list(people),
            "frames": frames,
            "warmup_s": warmup,
            "seconds": seconds,
            "seed": args.seed,
            "fps": FPS,
            "rate_hz": d0.rate_hz,
            "delay_ms": d0.delay_s * 1e3,
            "sensor_lag_ms": d0.sensor_lag_s * 1e3,
            "noise_m": NOISE_M,
            "errors_cm": list(ERRORS_CM),
            "delivery_ms": list(DELIVERY_MS),
            "settings": {name: st.to_dict() for name, st in plans.items()},
            "generate_s": round(gen_s, 2),
            "scenes": scene_info,
        },
        "load": {
            "loadavg_start": benchutil.rounded_loadavg(load_start),
            "loadavg_end": benchutil.rounded_loadavg(load_end),
            "runs": meters,
            **_load_summary(meters),
        },
        "target": target,
        "runs": runs,
        "profile": profile,
    }
    print_report(res)
    benchutil.write_results(res, json_path, png_path, plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())

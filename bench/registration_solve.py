"""bench_registration's part 2: ``Registrar.solve`` against cloud size, every pair's cloud filled
to exactly N with the samples that pair accepted over the stream, beside ``solve_pair`` alone
and a bare weighted Kabsch over the same points. See ``bench_registration``'s docstring."""

from __future__ import annotations

import dataclasses
import time
from array import array

import numpy as np
from benchutil import progress
from registration_frames import (
    FPS,
    MAIN,
    N_SENSORS,
    UNBOUNDED,
    pair_clouds,
    stats_ms,
)

from fusionkit.geometry import kabsch
from fusionkit.registration.registrar import Registrar, RegistrarSettings
from fusionkit.registration.solve import solve_pair

__all__ = ["SEED_FRAMES", "WARMUP_SOLVES", "run_solves"]

#: Stream frames part 2's registrars see through add_frame (sensors and pairs created).
SEED_FRAMES = 2 * N_SENSORS * FPS
WARMUP_SOLVES = 2


class _Feeder:
    """A pair's recorded chunks, cycled; each cycle shifted by the stream's span in time."""

    def __init__(self, chunks: list[tuple], span_ns: int):
        self.chunks, self.span_ns = chunks, span_ns
        self.k = 0
        self.per_s = len(chunks) / (span_ns / 1e9)  # chunks per stream second
        self.t_ns = 0

    def feed(self, cloud, *, points: int | None = None, chunks: int | None = None) -> None:
        """Add chunks to ``cloud`` until ``points`` pairs have gone in, or ``chunks`` chunks."""
        done = n = 0
        while (points is not None and done < points) or (chunks is not None and n < chunks):
            cyc, i = divmod(self.k, len(self.chunks))
            P, Q, w, j, t = self.chunks[i]
            self.t_ns = t + cyc * self.span_ns
            cloud.add(P, Q, w, j, self.t_ns)
            self.k += 1
            done += len(P)
            n += 1


def _now(feeders: dict) -> int:
    """The stream time of the newest samples fed."""
    return max(f.t_ns for f in feeders.values())


def run_solves(stream: list[tuple], samples: dict, sizes, rounds: int) -> dict:
    """Part 2: per cloud size, Registrar.solve of the 6 pairs, solve_pair and bare kabsch."""
    span_ns = stream[-1][1] - stream[0][1] + round(1e9 / FPS)
    clock = time.perf_counter_ns
    out = {}
    for n in sizes:
        reg = Registrar(
            RegistrarSettings(main_sensor=MAIN, cloud_capacity=n, cloud_per_cell=UNBOUNDED)
        )
        for args in stream[:SEED_FRAMES]:
            reg.add_frame(*args)
        for a, b in samples:  # a pair the first frames did not compare (pair_stats makes it)
            reg.pair_stats(a, b)
        clouds = pair_clouds(reg)
        feeders = {key: _Feeder(samples[key], span_ns) for key in clouds}
        unique = {key: int(sum(len(c[0]) for c in samples[key])) for key in clouds}
        for key, cloud in clouds.items():
            cloud.clear()
            feeders[key].feed(cloud, points=n)
            assert len(cloud) == n, (key, len(cloud), n)

        for _ in range(WARMUP_SOLVES):
            for key, cloud in clouds.items():
                feeders[key].feed(cloud, chunks=max(round(feeders[key].per_s), 1))
            reg.solve(_now(feeders))
        # Timed: the service's solve, alternating with the what-if without joint refinement.
        base = reg.settings
        variants = {True: base, False: dataclasses.replace(base, joint_refinement=False)}
        t_solve, t_norefine = array("q"), array("q")
        for r in range(rounds):
            for refine in (True, False) if r % 2 == 0 else (False, True):
                for key, cloud in clouds.items():
                    feeders[key].feed(cloud, chunks=max(round(feeders[key].per_s), 1))
                reg.settings = variants[refine]
                t = _now(feeders)
                a = clock()
                reg.solve(t)
                (t_solve if refine else t_norefine).append(clock() - a)
        reg.settings = base
        # solve_pair alone on each final cloud, alternating with a bare kabsch on the same points
        prior = tuple(reg.settings.depth_bias_prior_m)
        per_pair, t_sp_all, t_k_all = {}, array("q"), array("q")
        for (pa, pb), cloud in clouds.items():
            P, Q, w, j = cloud.arrays()
            times = cloud.times()
            sol = reg.pair_solution(pa, pb)
            initial = sol.transform if sol is not None else None
            t_sp, t_k = array("q"), array("q")
            for r in range(rounds):
                order = (0, 1) if r % 2 == 0 else (1, 0)
                for which in order:
                    a = clock()
                    if which == 0:
                        solve_pair(
                            P,
                            Q,
                            w,
                            j,
                            initial=initial,
                            source=pb,
                            target=pa,
                            depth_bias=prior,
                            t_ns=times,
                        )
                        t_sp.append(clock() - a)
                    else:
                        kabsch(P, Q, w)
                        t_k.append(clock() - a)
            t_sp_all.extend(t_sp)
            t_k_all.extend(t_k)
            per_pair[f"{pa}|{pb}"] = {
                "unique_samples": unique[(pa, pb)],
                "solve_pair_ms_p50": float(np.median(t_sp)) / 1e6,
                "kabsch_ms_p50": float(np.median(t_k)) / 1e6,
                "inliers": sol.inliers if sol is not None else None,
                "rms_cm": round(sol.rms_m * 100, 3) if sol is not None else None,
            }
        solve_st, norefine = stats_ms(t_solve), stats_ms(t_norefine)
        sp, kb = stats_ms(t_sp_all), stats_ms(t_k_all)
        n_pairs = len(clouds)
        sum_sp = sum(d["solve_pair_ms_p50"] for d in per_pair.values())
        regs = reg.registrations()
        out[str(n)] = {
            "cloud": n,
            "pairs": n_pairs,
            "points_total": n * n_pairs,
            # private: whether each pair is settled (no public accessor)
            "registered_pairs": sum(reg._pairs[k].registered for k in clouds),
            "registered_sensors": sum(r.status == "registered" for r in regs.values()),
            "solve": solve_st,
            "solve_per_pair_ms_p50": solve_st["p50_ms"] / n_pairs,
            "solve_without_joint_refinement": norefine,
            "joint_refinement_ms_p50": solve_st["p50_ms"] - norefine["p50_ms"],
            "kabsch": kb,
            "ratio_per_pair_p50": solve_st["p50_ms"] / n_pairs / kb["p50_ms"],
            "solve_pair": sp,
            "solve_pair_ratio_p50": sp["p50_ms"] / kb["p50_ms"],
            "sum_solve_pair_ms_p50": sum_sp,
            "rest_ms_p50": solve_st["p50_ms"] - sum_sp,
            "frames_waiting_p50": solve_st["p50_ms"] / 1e3 * N_SENSORS * FPS,
            "frames_waiting_max": solve_st["max_ms"] / 1e3 * N_SENSORS * FPS,
            "min_unique_share": min(min(unique[k], n) / n for k in clouds),
            "per_pair": per_pair,
        }
        d = out[str(n)]
        progress(
            f"  {n:>6} pairs/pair: solve p50 {solve_st['p50_ms']:.1f} ms "
            f"({d['registered_pairs']}/{n_pairs} pairs registered), solve_pair p50 "
            f"{sp['p50_ms']:.2f} ms, kabsch p50 {kb['p50_ms']:.3f} ms"
        )
    return out

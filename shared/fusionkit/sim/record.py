"""Write a simulated run to a recording file (docs/recording-format.md).

Body frames go in order of true capture time across sensors, each with its arrival time; truth
(true extrinsics and clock errors, joints at 120 Hz) goes in truth records only.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from fusionkit.formats.recording import RecordingWriter, SensorTruth
from fusionkit.sim.rig import RigSimulator, RigSpec

__all__ = ["write_simulation"]


def write_simulation(
    spec: RigSpec,
    duration_s: float,
    path: Path,
    chunk_s: float = 10.0,
    progress: Callable[[float], None] | None = None,
) -> dict[str, int]:
    """Simulate ``spec`` for ``duration_s`` into the recording at ``path``; returns counts."""
    if duration_s <= 0:
        raise ValueError(f"duration_s: must be positive, got {duration_s}")
    sim = RigSimulator(spec)
    meta = {
        "source": "fusionkit.sim",
        "seed": spec.seed,
        "duration_s": duration_s,
        "people": [
            {"person_id": p.person_id, "build": p.build.name, "motion": p.motion}
            for p in spec.people
        ],
    }
    with RecordingWriter(
        path,
        [s.info() for s in spec.sensors],
        meta,
        description=f"simulated rig, {len(spec.sensors)} Kinect v2",
    ) as w:
        w.write_truth_extrinsics(
            {
                s.sensor_id: SensorTruth(
                    s.cam2world, s.clock.offset_ns, s.clock.drift_ppm, s.clock.epoch_ns
                )
                for s in spec.sensors
            }
        )
        done = 0.0
        while done < duration_s - 1e-9:
            d = min(chunk_s, duration_s - done)
            chunk = sim.step(d)
            frames = [
                (int(sc.t_true_ns[k]), frame, int(sc.t_arrival_ns[k]))
                for sc in chunk.sensors.values()
                for k, frame in enumerate(sc.body_frames())
            ]
            frames.sort(key=lambda f: f[0])
            truth = chunk.truth_frames()
            t_truth = np.array([t.t_ns for t in truth])
            i = 0
            for t_true, frame, arrival in frames:  # interleave truth and frames by true time
                while i < len(truth) and t_truth[i] <= t_true:
                    w.write_truth(truth[i])
                    i += 1
                w.write_bodies(frame, t_arrival_ns=arrival)
            for t in truth[i:]:
                w.write_truth(t)
            done += d
            if progress:
                progress(done)
        return dict(w.counts)

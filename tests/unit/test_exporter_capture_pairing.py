"""The capture output joins each fused frame with the markers of its own tick, which the fuser
publishes just after the frame and which may come a few ticks late on a loaded machine (a frame
is held for HOLD_FRAMES more frames, or until the capture stops)."""

import asyncio
import dataclasses

import pytest

from fusionkit.export.capture_json import read_capture
from fusionkit.export.frame_v1 import Marker
from fusionkit_services.exporter.capture import HOLD_FRAMES, CaptureOutput
from tests.contract.test_messages import sample_fused_frame

PERIOD_NS = 33_333_333


def _frame(seq: int):
    base = sample_fused_frame()
    t = base.t_ns + seq * PERIOD_NS
    users = tuple(dataclasses.replace(u, t_ns=t, seq=seq) for u in base.users)
    return dataclasses.replace(base, t_ns=t, seq=seq, t_published_ns=t + 35_000_000, users=users)


@pytest.mark.parametrize("late_ticks", [0, HOLD_FRAMES - 1])
def test_each_frame_gets_the_markers_of_its_own_tick_arriving_after_it(tmp_path, late_ticks):
    markers_of_tick: dict[int, list[Marker]] = {}

    def extras(frame):  # the exporter's state: what has arrived for this frame's tick
        return markers_of_tick.get(frame.seq, []), []

    async def run():
        out = CaptureOutput(tmp_path, flush_interval_s=60.0, extras=extras)
        await out.start()
        await out.start_capture("pairs")
        for seq in range(10):
            out.offer(_frame(seq))
            # the fuser's order: the frame, then its tick's markers (one marker, id = seq),
            # here late_ticks frames later
            m = seq - late_ticks
            if m >= 0:
                markers_of_tick[m] = [Marker(m, (0.1 * m, 1.0, 2.0), 0.3)]
        for m in range(10 - late_ticks, 10):  # the rest come before the capture stops
            markers_of_tick[m] = [Marker(m, (0.1 * m, 1.0, 2.0), 0.3)]
        summary = await out.stop_capture("pairs")
        await out.stop()
        return summary

    summary = asyncio.run(run())
    cap = read_capture(tmp_path / "pairs" / "frames.jsonl")
    assert summary["frames"] == len(cap.frames) == 10
    # every frame, the last included (written at stop), with its own tick's marker
    assert [[m["id"] for m in f["markers"]] for f in cap.frames] == [[s] for s in range(10)]

"""bench_mesh's parent side: spawning the child processes (none is left running, whatever
happens) and one run of each measurement (latency, capture capacity, decode capacity) with its
figures."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import time
from typing import Any

import numpy as np
from benchutil import LoadMeter
from mesh_roles import FPS, HEADER, ROLES, pct_ms
from meshprocs import BenchError, child_main, free_port

__all__ = ["run_capture", "run_decode", "run_latency"]


class _Kid:
    """A benchmark child process and its control pipe (parent side)."""

    def __init__(self, ctx, role: str, args: dict, name: str) -> None:
        self.name = name
        self.conn, child_conn = ctx.Pipe()
        self.proc = ctx.Process(
            target=child_main, args=(ROLES[role], args, child_conn), name=name, daemon=True
        )
        self.proc.start()
        child_conn.close()

    def send(self, msg: Any) -> None:
        try:
            self.conn.send(msg)
        except OSError as exc:
            raise BenchError(f"{self.name}: cannot send {msg!r} (exited: {exc})") from None

    def expect(self, what: str, timeout_s: float) -> Any:
        """Wait for the child's `what` message; raise BenchError on error, exit or timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise BenchError(f"{self.name}: no {what!r} within {timeout_s:.0f} s")
            if self.conn.poll(min(remaining, 0.2)):
                try:
                    kind, data = self.conn.recv()
                except (EOFError, OSError):
                    self.proc.join(2)
                    raise BenchError(
                        f"{self.name} exited (code {self.proc.exitcode}) before {what!r}"
                    ) from None
                if kind == "error":
                    raise BenchError(f"{self.name} failed:\n{data}")
                if kind != what:
                    raise BenchError(f"{self.name}: expected {what!r}, got {kind!r}")
                return data
            if not self.proc.is_alive() and not self.conn.poll(0):
                raise BenchError(
                    f"{self.name} exited (code {self.proc.exitcode}) before sending {what!r}"
                )

    def finish(self, timeout_s: float = 20.0) -> None:
        """Wait for a clean exit; a child still running after `timeout_s` is an error."""
        self.proc.join(timeout_s)
        if self.proc.is_alive():
            self.kill()
            raise BenchError(f"{self.name} did not exit within {timeout_s:.0f} s (killed)")
        if self.proc.exitcode != 0:
            raise BenchError(f"{self.name} exited with code {self.proc.exitcode}")

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(5)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5)
        self.conn.close()


@contextlib.contextmanager
def _kids():
    """Spawn children with `spawn(role, args, name)`; on any exit, none is left running."""
    ctx = mp.get_context("spawn")
    started: list[_Kid] = []

    def spawn(role: str, args: dict, name: str) -> _Kid:
        kid = _Kid(ctx, role, args, name)
        started.append(kid)
        return kid

    try:
        yield spawn
    finally:
        for kid in started:
            kid.kill()


def _load(meter: LoadMeter, children_cpu_s: float) -> dict:
    """The meter's figures, the children's own CPU counted as the benchmark's, under this
    benchmark's names: the rest of the machine as ``other_load_cores``, and no ``wall_s`` (a
    run's figures are merged with these, and a capture run has a wall_s of its own)."""
    load = meter.stop(children_cpu_s)
    load["other_load_cores"] = load.pop("other_cores")
    del load["wall_s"]
    return load


def run_latency(mode: str, n: int, payloads, warm_s: float, dur_s: float) -> dict:
    """One latency run (two processes) of `mode` with `n` sensors; its figures."""
    n_warm, n_run = round(warm_s * FPS), round(dur_s * FPS)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    meter = LoadMeter()
    with _kids() as spawn:
        sub = spawn(f"lat-sub-{mode}", {"endpoint": endpoint}, f"{mode}-subscriber")
        sub.expect("ready", 90)
        pub_args = {
            "endpoint": endpoint,
            "sensors": n,
            "frames": n_warm + n_run,
            "payloads": payloads[:n],
        }
        pub = spawn(f"lat-pub-{mode}", pub_args, f"{mode}-publisher")
        pub.expect("ready", 90)
        meter.start()
        sub.send("mark")
        pres = pub.expect("result", warm_s + dur_s + 60)
        sub.send("stop")
        sres = sub.expect("result", 30)
        load = _load(meter, pres["cpu_s"] + sres["cpu_s"])
        pub.finish()
        sub.finish()
    seq, sensor = sres["seq"], sres["sensor"]
    win = (seq >= n_warm) & (seq < n_warm + n_run)
    lat = sres["latency_ns"][win]
    distinct = int(np.unique(sensor[win] * (1 << 32) + seq[win]).size)
    expected = n * n_run
    out = {
        "mode": mode,
        "sensors": n,
        "frames_expected": expected,
        "frames_received": distinct,
        "lost": expected - distinct,
        "duplicates": int(win.sum()) - distinct,
        "bridge_dropped": int(sres["bridge_dropped"]),
        "p50_ms": pct_ms(lat, 50),
        "p90_ms": pct_ms(lat, 90),
        "p99_ms": pct_ms(lat, 99),
        "max_ms": float(lat.max() / 1e6) if len(lat) else float("nan"),
        "mean_ms": float(lat.mean() / 1e6) if len(lat) else float("nan"),
        "payload_bytes_mean": float(np.mean([len(p) for s in payloads[:n] for p in s]))
        + (HEADER.size if mode == "floor" else 0),
        "pub": pres,
        "sub_cpu_s": sres["cpu_s"],
        **load,
    }
    if mode == "ours":
        out["components"] = {
            part: {
                "p50_ms": pct_ms(sres[f"{part}_ns"][win], 50),
                "p99_ms": pct_ms(sres[f"{part}_ns"][win], 99),
            }
            for part in ("wire", "handoff", "decode")
        }
    return out


def run_capture(n: int, sim_s: float, warm_s: float) -> dict:
    """Capture capacity with `n` sensors: sim -> stamp -> encode -> put, no pacing."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    meter = LoadMeter()
    with _kids() as spawn:
        sink = spawn("sink", {"endpoint": endpoint}, "sink")
        sink.expect("ready", 90)
        cap_args = {"endpoint": endpoint, "sensors": n, "sim_s": sim_s, "warmup_s": warm_s}
        cap = spawn("capture", cap_args, f"capture-{n}")
        cap.expect("ready", 90)
        meter.start()
        sink.send("mark")
        res = cap.expect("result", 120 + 20 * sim_s)
        sink.send("stop")
        sres = sink.expect("result", 30)
        load = _load(meter, res["cpu_s"])
        cap.finish()
        sink.finish()
    busy = res["sim_cpu_s"] + res["encode_cpu_s"] + res["put_cpu_s"]
    f = max(res["frames"], 1)
    realtime = res["sim_s"] / res["wall_s"]
    return {
        **res,
        "sink_received": sres["received"],
        "realtime_factor": realtime,
        "sensors_sustained": realtime * n,
        # per CPU second of the capture process (all its threads): independent of other load
        "sensors_per_core": res["sim_s"] / res["cpu_s"] * n,
        "cpu_share_of_wall": res["cpu_s"] / res["wall_s"],
        "sim_share": res["sim_cpu_s"] / busy,
        "encode_share": res["encode_cpu_s"] / busy,
        "put_share": res["put_cpu_s"] / busy,
        "sim_us_per_frame": res["sim_cpu_s"] / f * 1e6,
        "encode_us_per_frame": res["encode_cpu_s"] / f * 1e6,
        "put_us_per_frame": res["put_cpu_s"] / f * 1e6,
        # CPU of the process beyond the three timed parts: Zenoh's tx threads, loop overhead
        "other_threads_us_per_frame": (res["cpu_s"] - busy) / f * 1e6,
        # a source that costs nothing (a real sensor): encode + put alone, per core
        "sensors_if_free_source": f / (res["encode_cpu_s"] + res["put_cpu_s"]) / FPS,
        **load,
    }


def run_decode(credit: bool, payloads, warm_s: float, seconds: float) -> dict:
    """Decode capacity of one AsyncSubscriber + BodyFrameMsg.decode under a flood."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    meter = LoadMeter()
    name = "credit" if credit else "open"
    with _kids() as spawn:
        sub_args = {
            "endpoint": endpoint,
            "credit": credit,
            "payloads": payloads[:1],
            "decode_only_s": 1.0,
        }
        sub = spawn("decode-sub", sub_args, f"decode-subscriber-{name}")
        sub.expect("ready", 90)
        pub_args = {
            "endpoint": endpoint,
            "credit": credit,
            "payloads": payloads,
            "seconds": warm_s + seconds,
        }
        pub = spawn("flood-pub", pub_args, f"flood-publisher-{name}")
        pub.expect("ready", 90)
        meter.start()
        sub.send("mark")
        pres = pub.expect("result", warm_s + seconds + 60)
        sub.send("stop")
        sres = sub.expect("result", 30)
        load = _load(meter, pres["cpu_s"] + sres["cpu_s"])
        pub.finish()
        sub.finish()
    t = sres["t_done_ns"]
    measured = max(seconds - 0.5, 0.5)
    if len(t):
        lo = t[0] + int(warm_s * 1e9)
        in_window = int(((t >= lo) & (t < lo + int(measured * 1e9))).sum())
    else:
        in_window = 0
    rate = in_window / measured
    return {
        "mode": name,
        "key_count": len(payloads),
        "seconds": measured,
        "sent": pres["sent"],
        "received": sres["received"],
        "decoded": int(len(t)),
        "bridge_dropped": sres["dropped"],
        "decoded_per_s": rate,
        "sensors": rate / FPS,
        "decoded_per_sub_cpu_s": len(t) / sres["cpu_s"] if sres["cpu_s"] > 0 else None,
        "sensors_per_core": len(t) / sres["cpu_s"] / FPS if sres["cpu_s"] > 0 else None,
        "decode_only_per_s": sres["decode_only_per_s"],
        "decode_only_per_cpu_s": sres["decode_only_per_cpu_s"],
        "pub_cpu_s": pres["cpu_s"],
        "sub_cpu_s": sres["cpu_s"],
        **load,
    }

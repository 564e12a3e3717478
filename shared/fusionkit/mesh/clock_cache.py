"""A node's clock offsets kept across its restarts (issue 17: a restarted capture published
nothing until its first clock poll was done).

After every poll that gave every local clock a measured offset, :class:`ClockCache` writes
them (atomically) to its file, e.g. ``{state dir}/kinect-capture-{instance}.clock.json``::

    {"saved_wall_ns": 1766000000000000000,
     "clocks": {"kinect-0": {"identity": "sim seed=0 ...", "offset_ns": -41000000,
                             "t_local_ns": 1765999999990000000, "rtt_ns": 410000,
                             "drift_ppm": 12.5}, ...}}

A restarted node assumes them (``OffsetEstimator.assume``) and stamps mesh time at once; its
first poll, a third of a second later, replaces them. An entry is used only for the same
clock (its ``identity``: for a simulated sensor the rig's seed, size and start, which decide
its clock; for the host clock the mesh it was measured in) and only when the file is at most
``max_age_s`` old, so the drift uncorrected since (50 ppm at most: 15 ms in 300 s, less
where the drift was fitted) stays small. A file that cannot be a cache (not JSON, a field of
the wrong type or out of range) is said in the log and not used; the next save replaces it.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import orjson

from fusionkit.atomic import read_small_json, write_atomic
from fusionkit.timesync import OffsetEstimate

__all__ = ["ClockCache", "DEFAULT_MAX_AGE_S"]

#: How old a cache may be and still be assumed (s).
DEFAULT_MAX_AGE_S = 300.0
#: Limits of a plausible entry: an offset within a day, a round trip within the estimator's
#: 200 ms, a drift within 500 ppm (crystals are within 50).
_MAX_OFFSET_NS = 86_400 * 10**9
_MAX_RTT_NS = 200_000_000
_MAX_DRIFT_PPM = 500.0
#: A cache of 16 clocks is under 4 kB; anything much larger is not one.
_MAX_FILE_BYTES = 65_536
#: A file saved later than now by more than this is refused (the host's clock was stepped).
_FUTURE_SLACK_NS = 1_000_000_000


class CacheRefused(ValueError):
    """A cache file that this code did not write; the message names what is wrong."""


@dataclass(frozen=True)
class ClockCache:
    """The cache file of one node (see the module doc): ``identities`` maps each local clock's
    name to what decides that clock; ``max_age_s`` how old a usable cache may be."""

    path: Path
    identities: Mapping[str, str]
    max_age_s: float = DEFAULT_MAX_AGE_S

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_age_s) and self.max_age_s > 0):
            raise ValueError(f"max_age_s: must be a positive number, got {self.max_age_s!r}")

    def load(self, now_wall_ns: int, log: logging.Logger) -> dict[str, OffsetEstimate]:
        """The cached estimates usable now, by clock name ({} when there is no usable file;
        a refused one is said in ``log``)."""
        try:
            doc = _read(self.path)
        except CacheRefused as exc:
            log.warning("clock cache %s not used: %s", self.path, exc)
            return {}
        except OSError as exc:
            log.warning("clock cache %s not readable: %s", self.path, exc)
            return {}
        if doc is None:
            return {}
        saved, clocks = doc
        age_ns = now_wall_ns - saved
        if age_ns < -_FUTURE_SLACK_NS or age_ns > self.max_age_s * 1e9:
            log.info(
                "clock cache %s is %.0f s old (at most %.0f s): not used",
                self.path,
                age_ns / 1e9,
                self.max_age_s,
            )
            return {}
        return {
            name: est
            for name, (identity, est) in clocks.items()
            if self.identities.get(name) == identity
        }

    def save(self, estimates: Mapping[str, OffsetEstimate], now_wall_ns: int) -> None:
        """Keep the measured ``estimates`` of the clocks named in ``identities`` (OSError when
        the file cannot be written)."""
        clocks = {
            name: {
                "identity": self.identities[name],
                "offset_ns": e.offset_ns,
                "t_local_ns": e.t_local_ns,
                "rtt_ns": e.rtt_ns,
                "drift_ppm": e.drift_ppm,
            }
            for name, e in estimates.items()
            if name in self.identities
        }
        write_atomic(self.path, orjson.dumps({"saved_wall_ns": now_wall_ns, "clocks": clocks}))


def _read(path: Path) -> tuple[int, dict[str, tuple[str, OffsetEstimate]]] | None:
    """(saved_wall_ns, {name: (identity, estimate)}), None when there is no file."""
    doc = read_small_json(path, _MAX_FILE_BYTES, CacheRefused)
    if doc is None:
        return None
    if not isinstance(doc, dict):
        raise CacheRefused("expected an object")
    saved = _int(doc, "saved_wall_ns", 0, 2**63 - 1)
    clocks = doc.get("clocks")
    if not isinstance(clocks, dict):
        raise CacheRefused('"clocks": expected an object')
    return saved, {str(name): _entry(name, entry) for name, entry in clocks.items()}


def _entry(name: str, entry: object) -> tuple[str, OffsetEstimate]:
    if not isinstance(entry, dict):
        raise CacheRefused(f"clocks[{name}]: expected an object")
    at = f"clocks[{name}]."
    identity = entry.get("identity")
    if not isinstance(identity, str):
        raise CacheRefused(f"{at}identity: expected a string")
    drift = entry.get("drift_ppm")
    if not (isinstance(drift, int | float) and not isinstance(drift, bool)):
        raise CacheRefused(f"{at}drift_ppm: expected a number, got {drift!r}")
    if not abs(drift) <= _MAX_DRIFT_PPM:  # NaN fails too
        raise CacheRefused(f"{at}drift_ppm: expected a number within ±{_MAX_DRIFT_PPM:g}")
    estimate = OffsetEstimate(
        offset_ns=_int(entry, "offset_ns", -_MAX_OFFSET_NS, _MAX_OFFSET_NS, at),
        rtt_ns=_int(entry, "rtt_ns", 0, _MAX_RTT_NS, at),
        t_local_ns=_int(entry, "t_local_ns", 0, 2**63 - 1, at),
        drift_ppm=float(drift),
        polls=0,
        samples=0,
    )
    return identity, estimate


def _int(d: dict, key: str, lo: int, hi: int, at: str = "") -> int:
    v = d.get(key)
    if type(v) is not int or not lo <= v <= hi:
        raise CacheRefused(f"{at}{key}: expected an integer in [{lo}, {hi}], got {v!r}")
    return v

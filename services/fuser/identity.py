"""The fuser's user ids across restarts (issue 17: a restarted fuser began again at user 1, so
a consumer saw a new person under an id it already knew).

Ids are handed out in increasing order. The fuser keeps, in
``{state dir}/fuser-{instance}.ids.json`` (``fusionkit.mesh.config.state_dir``), a
*reservation*: ``{"reserved_until": N}``, an id no run has handed out yet. Every id below N may
have been published; none from N on has. At start a run begins at the saved N and reserves
``N + ID_BLOCK`` before it publishes anything; each time its next id reaches the reservation
it reserves a further block, before the frame that holds the new id is published. So ids are
never reused by a restart, at the cost of at most ``ID_BLOCK`` unused ids per restart, and the
file is written once per ``ID_BLOCK`` new users rather than at each.

A file that cannot be what a fuser wrote (not JSON, a wrong type, an id out of range) is moved
aside (``.refused``), said in the log, and the run begins at 1: the fused frames' ``epoch_ns``
still tells the consumers that the fuser restarted.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import orjson

from fusionkit.atomic import free_name, read_small_json, remove_leftovers, write_atomic
from fusionkit.mesh.config import state_dir
from fusionkit.mesh.keys import validate_id

__all__ = ["ID_BLOCK", "MAX_USER_ID", "UserIdReservation", "ids_file"]

#: Ids reserved at a time (each reservation is one small atomic write).
ID_BLOCK = 64
#: The largest reservation read from a file (a 32-bit signed int, what clients' own code
#: may hold an id in; a fuser hands out 64 ids per restart, so it is never reached).
MAX_USER_ID = 2**31 - 1
#: A reservation file is a few dozen bytes; anything much larger is not one.
_MAX_FILE_BYTES = 4096


def ids_file(instance: str) -> Path:
    """Where fuser instance ``instance`` keeps its id reservation (the id checked: a path
    chunk)."""
    validate_id("instance", instance)
    return state_dir(os.environ) / f"fuser-{instance}.ids.json"


class ReservationRefused(ValueError):
    """A reservation file that no fuser wrote; the message names what is wrong."""


def _read(path: Path) -> int | None:
    """The saved reservation, None when there is none; ReservationRefused naming the fault."""
    doc = read_small_json(path, _MAX_FILE_BYTES, ReservationRefused)
    if doc is None:
        return None
    if not isinstance(doc, dict) or "reserved_until" not in doc:
        raise ReservationRefused('expected an object with "reserved_until"')
    n = doc["reserved_until"]
    if type(n) is not int or not 1 <= n <= MAX_USER_ID:
        raise ReservationRefused(f"reserved_until: expected an int 1..{MAX_USER_ID}, got {n!r}")
    return n


@dataclass
class UserIdReservation:
    """The ids a fuser run may hand out: from :attr:`first_id`, below :attr:`reserved_until`
    (kept in :attr:`path`, see the module docstring). Not thread-safe; one writer per file."""

    path: Path
    first_id: int
    reserved_until: int
    log: logging.Logger

    @classmethod
    def start(cls, path: Path, log: logging.Logger) -> UserIdReservation:
        """Begin a run: read the saved reservation (a refused file moved aside), reserve the
        first block. A reservation that cannot be written is said and the run goes on (ids
        may then repeat after the next restart; the epoch still changes)."""
        remove_leftovers(path)
        try:
            saved = _read(path)
        except (ReservationRefused, OSError) as exc:
            aside = free_name(path.with_name(path.name + ".refused"))
            try:
                os.replace(path, aside)
                where = f"moved aside to {aside}"
            except OSError as move_exc:
                where = f"could not be moved aside ({move_exc})"
            log.error(
                "user id reservation %s refused: %s; %s, user ids begin at 1", path, exc, where
            )
            saved = None
        first = saved or 1
        if saved is not None:
            log.info("user ids begin at %d (reserved by an earlier run, %s)", first, path)
        self = cls(path, first, first, log)
        self.cover(first)
        return self

    def cover(self, next_id: int) -> None:
        """Make sure ``next_id`` (the id the next new user gets) and the ones before it are
        reserved, writing a new block when they are not; call it after each fused frame,
        before publishing it."""
        if next_id < self.reserved_until:
            return
        until = next_id + ID_BLOCK
        try:
            write_atomic(self.path, orjson.dumps({"reserved_until": until}))
        except OSError as exc:  # the ids still go out; only a later restart may repeat them
            self.log.error("user id reservation %s not saved: %s", self.path, exc)
        self.reserved_until = until

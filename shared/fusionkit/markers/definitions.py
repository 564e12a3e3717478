"""Rigid-body definitions in a TOML file: read, validated, changed, written atomically.

The file (``fusionkit rigid define NAME`` writes it through the fuser, which owns it)::

    # FusionKit rigid-body definitions
    version = 1

    [bodies."wand"]
    markers = [
      [0.0, 0.1, 0.0],
      [0.0, -0.05, 0.01],
      [0.03, -0.05, -0.02],
    ]

``markers``: (n, 3) metres in the body frame (centred on their centroid when read). Every body
is checked as the tracker checks it (:func:`~.rigid.check_definition` and
:func:`~.rigid.check_distinct_bodies` against the matching threshold); a file that breaks a
rule is refused with a ValueError naming the body and the field.
"""

from __future__ import annotations

import json
import os
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fusionkit.atomic import write_atomic
from fusionkit.markers.rigid import (
    RigidBodyDefinition,
    check_definition,
    check_distinct_bodies,
)

__all__ = [
    "FILE_VERSION",
    "MAX_BODIES",
    "RIGID_FILE_NAME",
    "define",
    "dumps_definitions",
    "load_definitions",
    "parse_definitions",
    "remove",
    "save_definitions",
    "validate",
]

FILE_VERSION = 1
#: The definitions' file name in the state folder (``fusionkit.mesh.config.state_dir``).
RIGID_FILE_NAME = "rigid_bodies.toml"


#: At most this many bodies in one file (and in one fuser).
MAX_BODIES = 64


def validate(defs: Iterable[RigidBodyDefinition], threshold_m: float) -> list[RigidBodyDefinition]:
    """The definitions as a list, each checked on its own and against the ones before it
    (ValueError naming the body)."""
    out = list(defs)
    if len(out) > MAX_BODIES:
        raise ValueError(f"bodies: at most {MAX_BODIES}, got {len(out)}")
    names = [b.name for b in out]
    for k, b in enumerate(out):
        if b.name in names[:k]:
            raise ValueError(f"bodies: {b.name!r} is defined twice")
        check_definition(b, threshold_m)
        check_distinct_bodies(b, out[:k], threshold_m)
    return out


def parse_definitions(d: Any, threshold_m: float) -> list[RigidBodyDefinition]:
    """Definitions from the file's parsed object (``{"version": 1, "bodies": {name: {"markers":
    [[x, y, z], ...]}}}``); ValueError naming the field."""
    if not isinstance(d, Mapping):
        raise ValueError(f"rigid bodies: expected a table, got {type(d).__name__}")
    v = d.get("version", FILE_VERSION)
    if v != FILE_VERSION:
        raise ValueError(f"version: this reader reads version {FILE_VERSION}, got {v!r}")
    bodies = d.get("bodies", {})
    if not isinstance(bodies, Mapping):
        raise ValueError("bodies: expected a table of bodies by name")
    out = []
    for name, body in bodies.items():
        if not isinstance(body, Mapping) or "markers" not in body:
            raise ValueError(f"bodies.{name}.markers: missing")
        markers = body["markers"]
        ok = isinstance(markers, list) and all(
            isinstance(m, list)
            and len(m) == 3
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in m)
            for m in markers
        )
        if not ok:
            raise ValueError(f"bodies.{name}.markers: expected a list of [x, y, z] numbers (m)")
        try:
            out.append(RigidBodyDefinition(name, np.array(markers, dtype=np.float64)))
        except ValueError as exc:
            raise ValueError(f"bodies.{name}: {exc}") from None
    return validate(out, threshold_m)


def load_definitions(path: str | os.PathLike, threshold_m: float) -> list[RigidBodyDefinition]:
    """The definitions in a TOML file (none when it does not exist); ValueError naming the
    file and the field when it is malformed."""
    p = Path(path)
    if not p.exists():
        return []
    try:
        d = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{p}: not a TOML file ({exc})") from None
    try:
        return parse_definitions(d, threshold_m)
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from None


def dumps_definitions(defs: Iterable[RigidBodyDefinition]) -> str:
    """The TOML text of the definitions (markers to 0.1 mm)."""
    lines = [
        "# FusionKit rigid-body definitions (fusionkit rigid define | list | remove)",
        f"version = {FILE_VERSION}",
    ]
    for b in defs:
        lines += ["", f"[bodies.{json.dumps(b.name)}]", "markers = ["]
        for x, y, z in np.round(b.points, 4).tolist():
            lines.append(f"  [{x + 0.0!r}, {y + 0.0!r}, {z + 0.0!r}],")
        lines.append("]")
    return "\n".join(lines) + "\n"


def save_definitions(path: str | os.PathLike, defs: Iterable[RigidBodyDefinition]) -> Path:
    """Write the definitions to ``path`` atomically (write-then-rename)."""
    return write_atomic(path, dumps_definitions(defs).encode())


def define(
    defs: Iterable[RigidBodyDefinition],
    name: str,
    positions: npt.ArrayLike,
    threshold_m: float,
) -> list[RigidBodyDefinition]:
    """The definitions with body ``name`` made from markers seen now, positions (n, 3) m
    (replacing a body of that name); ValueError naming what is wrong, the old list kept."""
    new = RigidBodyDefinition.from_markers(name, positions)
    rest = [b for b in defs if b.name != name]
    return validate([*rest, new], threshold_m)


def remove(defs: Iterable[RigidBodyDefinition], name: str) -> list[RigidBodyDefinition]:
    """The definitions without ``name``; KeyError naming the bodies there are."""
    defs = list(defs)
    if all(b.name != name for b in defs):
        known = ", ".join(b.name for b in defs) or "none"
        raise KeyError(f"no rigid body {name!r}; defined: {known}")
    return [b for b in defs if b.name != name]

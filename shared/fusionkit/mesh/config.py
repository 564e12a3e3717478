"""Typed service configuration: a dataclass from a JSON file, then the environment, then flags.

Each service declares one frozen dataclass of its options. ``load_config`` reads them in the
order of the design rules — file, then ``FUSIONKIT_<FIELD>`` environment variables, then
command-line flags (flags win) — converts each value to the field's type and refuses anything
it cannot use with a message that names the option and where it came from. Field types:
``str``, ``int``, ``float``, ``bool``, ``tuple[X, ...]`` (comma-separated in the environment),
``X | None``, and ``Mapping[str, Any]`` / ``dict`` (a JSON object; its JSON text in the
environment), whose values the dataclass checks itself. This is called
in ``__main__`` only; the service code receives the finished object.

The Zenoh side (:class:`~fusionkit.mesh.session.MeshSettings`) is configured the same way by
``mesh_settings``, from ``--zenoh-config``/``FUSIONKIT_ZENOH_CONFIG`` and the common flags.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import types
import typing
from collections.abc import Callable, Mapping
from functools import partial
from pathlib import Path
from typing import Any

import orjson

from fusionkit.mesh.session import MeshSettings

__all__ = [
    "bind_config",
    "config_group",
    "state_dir",
    "ConfigError",
    "CommonOptions",
    "add_common_arguments",
    "common_options",
    "load_config",
    "mesh_settings",
]

ENV_PREFIX = "FUSIONKIT_"


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names the option and its source."""


def _convert(value: Any, typ: Any, where: str) -> Any:
    origin = typing.get_origin(typ)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if value is None or (isinstance(value, str) and value.strip().lower() in ("", "none")):
            return None
        return _convert(value, args[0], where)
    if origin in (dict, Mapping) or typ in (dict, Mapping):
        # An object of options (e.g. the fuser's filters): a JSON object in a file, or its
        # JSON text in the environment or a flag. Its values are the dataclass's to check.
        if isinstance(value, str):
            try:
                value = orjson.loads(value)
            except orjson.JSONDecodeError as exc:
                raise ConfigError(
                    f"{where}: expected a JSON object, got {value!r} ({exc})"
                ) from None
        if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
            raise ConfigError(f"{where}: expected an object of named options, got {value!r}")
        return dict(value)
    if origin is tuple:
        item = typing.get_args(typ)[0]
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return tuple(_convert(v, item, f"{where}[{i}]") for i, v in enumerate(value))
    if typ is bool:
        if isinstance(value, bool):
            return value
        s = str(value).strip().lower()
        if s in ("1", "true", "yes", "on"):
            return True
        if s in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{where}: expected true/false (or 1/0), got {value!r}")
    if typ is int:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        try:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError
            return int(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected an integer, got {value!r}") from None
    if typ is float:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected a number, got {value!r}") from None
    if typ is str:
        if not isinstance(value, str | int | float) or isinstance(value, bool):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return str(value)
    raise TypeError(f"{where}: unsupported option type {typ!r}")


def load_config(
    cls: type,
    *,
    file: str | os.PathLike | None = None,
    env: Mapping[str, str] | None = None,
    flags: Mapping[str, Any] | None = None,
):
    """Build ``cls`` (a dataclass) from a JSON file, then ``FUSIONKIT_<FIELD>`` env, then flags.

    ``flags`` maps field names to values; ``None`` means "not given on the command line".
    Unknown keys in the file are refused (a typo would otherwise be silently ignored).
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    if file is not None:
        path = Path(file)
        try:
            data = orjson.loads(path.read_bytes())
        except FileNotFoundError:
            raise ConfigError(f"config file {path}: not found") from None
        except orjson.JSONDecodeError as exc:
            raise ConfigError(f"config file {path}: not valid JSON ({exc})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"config file {path}: expected a JSON object of options")
        unknown = sorted(set(data) - set(fields))
        if unknown:
            raise ConfigError(
                f"config file {path}: unknown option(s) {', '.join(unknown)}; "
                f"valid: {', '.join(sorted(fields))}"
            )
        for k, v in data.items():
            values[k] = _convert(v, hints[k], f"{path}: {k}")
    for name in fields:
        var = ENV_PREFIX + name.upper()
        if env and var in env:
            values[name] = _convert(env[var], hints[name], f"environment {var}")
    for name, v in (flags or {}).items():
        if v is None:
            continue
        if name not in fields:
            raise ConfigError(f"--{name.replace('_', '-')}: not an option of {cls.__name__}")
        values[name] = _convert(v, hints[name], f"--{name.replace('_', '-')}")
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{cls.__name__}: {exc}") from None


@dataclasses.dataclass(frozen=True)
class CommonOptions:
    """Options every service takes (flags / ``FUSIONKIT_*`` environment)."""

    zenoh_config: str | None = None
    mode: str | None = None
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast: bool | None = None
    prefix: str = "fusionkit"
    instance: str | None = None
    log_level: str = "INFO"
    log_format: str = "text"


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """The mesh flags shared by every service and by ``fusionkit sub|get|ps``."""
    g = parser.add_argument_group("mesh (also FUSIONKIT_* environment variables)")
    g.add_argument("--zenoh-config", metavar="FILE.json5", help="a Zenoh JSON5 config file")
    g.add_argument("--mode", choices=("peer", "client", "router"), help="Zenoh mode (peer)")
    g.add_argument(
        "--listen", action="append", metavar="EP", help="listen endpoint, e.g. tcp/0.0.0.0:7447"
    )
    g.add_argument(
        "--connect", action="append", metavar="EP", help="connect endpoint, e.g. tcp/10.0.0.5:7447"
    )
    g.add_argument(
        "--no-multicast",
        dest="multicast",
        action="store_const",
        const=False,
        help="disable multicast scouting (use explicit endpoints)",
    )
    g.add_argument("--prefix", help="key-space prefix (fusionkit)")
    g.add_argument("--instance", help="this instance's id (default: the host name)")
    g.add_argument("--log-level", help="DEBUG, INFO, WARNING or ERROR")
    g.add_argument("--log-format", choices=("text", "json"))


def common_options(args: argparse.Namespace, env: Mapping[str, str] | None = None) -> CommonOptions:
    env = os.environ if env is None else env
    flags: dict[str, Any] = {
        f.name: getattr(args, f.name, None) for f in dataclasses.fields(CommonOptions)
    }
    for name in ("listen", "connect"):
        if flags[name] is not None:
            flags[name] = tuple(flags[name])
    return load_config(CommonOptions, env=env, flags=flags)


def mesh_settings(opts: CommonOptions, **defaults: Any) -> MeshSettings:
    """MeshSettings from the common options; ``defaults`` apply where nothing was given."""
    given = {
        "config_file": opts.zenoh_config,
        "mode": opts.mode,
        "listen": opts.listen or None,
        "connect": opts.connect or None,
        "multicast": opts.multicast,
        "prefix": opts.prefix,
    }
    merged = {k: v for k, v in defaults.items() if v is not None}
    merged.update({k: v for k, v in given.items() if v is not None})
    return MeshSettings(**merged)


def state_dir(env: Mapping[str, str]) -> Path:
    """Where a service keeps its state and files when not told otherwise:
    ``$FUSIONKIT_STATE_DIR``, else ``$XDG_STATE_HOME/fusionkit``, else
    ``~/.local/state/fusionkit`` (not the working directory: ``fusionkit up`` may be started
    anywhere)."""
    if env.get("FUSIONKIT_STATE_DIR"):
        return Path(env["FUSIONKIT_STATE_DIR"])
    if env.get("XDG_STATE_HOME"):
        return Path(env["XDG_STATE_HOME"]) / "fusionkit"
    return Path.home() / ".local" / "state" / "fusionkit"


def config_group(parser: argparse.ArgumentParser, title: str) -> argparse._ArgumentGroup:
    """A service's flag group ``title``, starting with ``--config FILE.json``."""
    group = parser.add_argument_group(title)
    group.add_argument("--config", metavar="FILE.json", help="options as a JSON object")
    return group


def bind_config(
    main: Callable[..., Any], config: type, args: argparse.Namespace, flags: Mapping[str, Any]
) -> partial:
    """``main`` bound to its ``config`` (a dataclass) loaded from ``--config``, the
    ``FUSIONKIT_*`` environment and the flags (:func:`load_config`)."""
    return partial(main, cfg=load_config(config, file=args.config, env=os.environ, flags=flags))

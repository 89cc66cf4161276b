"""Typed configuration: one pydantic model per process, loaded in layers.

Precedence, lowest to highest (the README states the same):

1. the model's defaults;
2. the TOML file (``configs/<name>.toml`` shipped with the package, or ``--config
   PATH``), read as the table ``[<name>]`` or as top-level keys;
3. environment variables ``TELEGRASP_<NAME>__<FIELD>`` (nested sections with
   another ``__``, e.g. ``TELEGRASP_EXECUTOR__ROBOT__SOLVER_ITERATIONS=150``);
4. command-line flags.

A bad value fails at start-up with :class:`ConfigError`, whose message names
the field, the value, where it came from and what is allowed.
"""

from __future__ import annotations

import ipaddress
import os
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, Mapping, TypeVar, get_args

from pydantic import BaseModel, ValidationError
from pydantic_core import to_jsonable_python

ENV_PREFIX = "TELEGRASP_"
M = TypeVar("M", bound=BaseModel)


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message says why."""


def default_config_dir() -> Path:
    """``$TELEGRASP_CONFIG_DIR``, else the configuration shipped with the package.

    The shipped files are the package data ``telegrasp.configs`` (the checkout's
    ``configs/`` folder in an editable install), found with
    :mod:`importlib.resources`, so an installed copy works from any folder.
    """
    env = os.environ.get(ENV_PREFIX + "CONFIG_DIR")
    if env:
        return Path(env)
    return Path(str(resources.files("telegrasp.configs")))


def parse_host_port(text: str) -> tuple[str, int]:
    """Split ``"HOST:PORT"`` (``"[::1]:PORT"`` for IPv6) into its parts.

    Raises
    ------
    ValueError
        When the text has no port, or the port is not 0..65535.
    """
    text = text.strip()
    if text.startswith("["):
        host, sep, port = text[1:].partition("]:")
    else:
        host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{text!r} is not HOST:PORT with a port 0..65535")
    return host, int(port)


def format_host_port(host: str, port: int) -> str:
    """Inverse of :func:`parse_host_port`."""
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _deep_merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _deep_merge(dict(out[key]), value)
        else:
            out[key] = value
    return out


def _without_none(values: Mapping[str, Any]) -> dict[str, Any]:
    """Drop unset (``None``) flags at every level, so they never hide a lower layer."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, Mapping):
            value = _without_none(value)
            if not value:
                continue
        if value is not None:
            out[key] = value
    return out


def _read_toml(path: Path, name: str) -> dict[str, Any]:
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    section = data.get(name, data)
    if not isinstance(section, dict):
        raise ConfigError(f"{path}: [{name}] must be a table")
    return section


def _env_layer(name: str, environ: Mapping[str, str]) -> dict[str, Any]:
    prefix = f"{ENV_PREFIX}{name.upper()}__"
    out: dict[str, Any] = {}
    for key, value in environ.items():
        if not key.startswith(prefix):
            continue
        path = [part.lower() for part in key[len(prefix) :].split("__") if part]
        node = out
        for part in path[:-1]:
            node = node.setdefault(part, {})
        if path:
            node[path[-1]] = value
    return out


def _sources(layers: list[tuple[str, Mapping[str, Any]]], loc: tuple[Any, ...]) -> str:
    """Name the highest layer that set the field at ``loc``."""
    for label, layer in reversed(layers):
        node: Any = layer
        for part in loc:
            if isinstance(node, Mapping) and str(part) in node:
                node = node[str(part)]
            else:
                break
        else:
            return str(label)
    return "default"


#: What a TOML file or an environment variable writes for "no value", where a setting
#: may have none (TOML has no null): ``notch_hz = "none"``, ``..._NOTCH_HZ=none``.
NONE_WORDS = frozenset({"none", "null"})


def _allows_none(annotation: Any) -> bool:
    return annotation is None or type(None) in get_args(annotation)


def _nones(model: type[BaseModel], values: Mapping[str, Any]) -> dict[str, Any]:
    """``values`` with "none" (any case) turned into None where the field may be None."""
    out = dict(values)
    for key, value in values.items():
        field = model.model_fields.get(key)
        if field is None:
            continue
        ann = field.annotation
        if isinstance(value, Mapping) and isinstance(ann, type) and issubclass(ann, BaseModel):
            out[key] = _nones(ann, value)
        elif isinstance(value, str) and value.strip().lower() in NONE_WORDS and \
                _allows_none(ann):
            out[key] = None
    return out


def config_layers(name: str, *, path: Path | None = None,
                  overrides: Mapping[str, Any] | None = None,
                  environ: Mapping[str, str] | None = None
                  ) -> list[tuple[str, Mapping[str, Any]]]:
    """The layers :func:`load_config` merges, lowest first, each with its label: the TOML
    file (its path), ``environment``, ``command line`` (the defaults are the model's).

    Raises
    ------
    ConfigError
        When an explicit ``path`` does not exist or a file is not valid TOML.
    """
    layers: list[tuple[str, Mapping[str, Any]]] = []
    file = path if path is not None else default_config_dir() / f"{name}.toml"
    if path is not None and not file.exists():
        raise ConfigError(f"config file {file} does not exist")
    if file.exists():
        layers.append((str(file), _read_toml(file, name)))
    layers.append(("environment", _env_layer(name, os.environ if environ is None else environ)))
    layers.append(("command line", _without_none(overrides or {})))
    return layers


def show_config(model: type[BaseModel], name: str, *, path: Path | None = None,
                environ: Mapping[str, str] | None = None) -> list[tuple[str, Any, str]]:
    """``(setting, value, source)`` of every setting of the merged configuration (values as
    JSON would have them), e.g.
    ``("commander.decoder.method", "cca", "default")``: what ``telegrasp config show``
    prints.

    Raises
    ------
    ConfigError
        As :func:`load_config`.
    """
    config = load_config(model, name, path=path, environ=environ)
    layers = config_layers(name, path=path, environ=environ)
    rows: list[tuple[str, Any, str]] = []

    def walk(obj: BaseModel, loc: tuple[str, ...]) -> None:
        for fname in type(obj).model_fields:
            value = getattr(obj, fname)
            if isinstance(value, BaseModel):
                walk(value, (*loc, fname))
            else:
                rows.append((".".join((name, *loc, fname)), to_jsonable_python(value),
                             _sources(layers, (*loc, fname))))

    walk(config, ())
    return rows


def load_config(
    model: type[M],
    name: str,
    *,
    path: Path | None = None,
    overrides: Mapping[str, Any] | None = None,
    environ: Mapping[str, str] | None = None,
) -> M:
    """Build ``model`` from defaults, TOML, environment and CLI overrides.

    Parameters
    ----------
    model : type
        The pydantic model of the process (``ExecutorConfig``, ...).
    name : str
        Its section name: ``executor``, ``commander`` or ``network``.
    path : Path, optional
        A TOML file to read instead of ``configs/<name>.toml``.  A missing
        default file is fine; a missing explicit one is an error.
    overrides : mapping, optional
        Values from command-line flags (``None`` values are ignored), nested
        dicts for sections.
    environ : mapping, optional
        The environment to read (``os.environ`` by default).

    Raises
    ------
    ConfigError
        Naming every bad field, its value, its source and what is allowed.
    """
    layers = config_layers(name, path=path, overrides=overrides, environ=environ)
    merged: dict[str, Any] = {}
    for _, layer in layers:
        merged = _deep_merge(merged, layer)
    merged = _nones(model, merged)
    try:
        return model.model_validate(merged)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            field = ".".join(str(p) for p in err["loc"])
            source = _sources(layers, err["loc"])
            if err["type"] == "extra_forbidden":
                allowed = ", ".join(sorted(_field_names(model, err["loc"][:-1])))
                lines.append(f"  {name}.{field}: unknown setting (from {source}); known: {allowed}")
            else:
                lines.append(
                    f"  {name}.{field} = {err.get('input')!r} (from {source}): {err['msg']}"
                )
        raise ConfigError(f"invalid {name} configuration:\n" + "\n".join(lines)) from None


def _field_names(model: type[BaseModel], loc: tuple[Any, ...]) -> list[str]:
    current: Any = model
    for part in loc:
        field = current.model_fields.get(str(part)) if hasattr(current, "model_fields") else None
        if field is None or not isinstance(field.annotation, type):
            return []
        current = field.annotation
    return list(getattr(current, "model_fields", {}))


def describe(model: type[BaseModel], prefix: str = "") -> list[tuple[str, str, str]]:
    """(field path, default, description) for every field, sections flattened.

    Used by ``telegrasp config show`` and the README's configuration table.
    """
    rows: list[tuple[str, str, str]] = []
    for fname, field in model.model_fields.items():
        ann = field.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            rows.extend(describe(ann, prefix + fname + "."))
        else:
            default = (
                "" if field.is_required() else repr(field.get_default(call_default_factory=True))
            )
            rows.append((prefix + fname, default, field.description or ""))
    return rows

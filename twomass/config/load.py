"""Reading a configuration: the defaults, the user's TOML files on top, every key validated.

``load_config`` merges user TOML files over ``twomass/defaults.toml`` (the only
place where the paper's values are written down) and validates every key: an
unknown key, a wrong type, a NaN or a value outside its physical range raises
:class:`ConfigError` naming the key.
"""

from __future__ import annotations

import dataclasses
import math
import os
import stat
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from .schema import TWIN_FROM_MODEL, Config, optional_keys

__all__ = ["default_config", "load_config", "parse_toml", "read_toml"]


TOML_MAX_BYTES = 1 << 20
"""The largest TOML file read (a configuration or a sweep spec is a few kB)."""


def read_toml(path: Path, what: str = "config") -> dict[str, Any]:
    """The TOML file at ``path`` as a dict; ``what`` names it in the one-line error.

    Only a regular file of at most :data:`TOML_MAX_BYTES` is read: a FIFO would
    block forever and ``/dev/zero`` never ends.

    Raises
    ------
    ConfigError
        A missing, unreadable, special, oversized, non-UTF-8, malformed or too deeply nested file.
    """
    try:
        with open(path, "rb", opener=_open_nonblocking) as f:
            st = os.fstat(f.fileno())
            if not stat.S_ISREG(st.st_mode):
                kind = "a directory" if stat.S_ISDIR(st.st_mode) else "not a regular file"
                raise ConfigError(f"{what}: {path} is {kind}, not a TOML file")
            text = f.read(TOML_MAX_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"{what}: file not found: {path}") from None
    except IsADirectoryError:
        raise ConfigError(f"{what}: {path} is a directory, not a TOML file") from None
    except OSError as exc:
        raise ConfigError(f"{what}: cannot read {path}: {exc.strerror or exc}") from None
    if len(text) > TOML_MAX_BYTES:
        raise ConfigError(f"{what}: {path} is larger than {TOML_MAX_BYTES // 1024} kB; not a configuration")
    try:
        decoded = text.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{what}: {path} is not UTF-8 text") from None
    return parse_toml(decoded, path, what)


def parse_toml(text: str, path: str | Path, what: str = "config") -> dict[str, Any]:
    """TOML ``text`` (of the file ``path``) as a dict: the one home of parsing TOML and of its one-line errors.

    Raises
    ------
    ConfigError
        Malformed or too deeply nested TOML.
    """
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what}: malformed TOML in {path}: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{what}: {path} nests tables or arrays too deeply") from None


def _open_nonblocking(path: str, flags: int) -> int:
    """``open`` without blocking on a FIFO that has no writer (it is refused as not a regular file)."""
    return os.open(path, flags | os.O_NONBLOCK)


def _defaults() -> dict[str, Any]:
    text = resources.files("twomass").joinpath("defaults.toml").read_text(encoding="utf-8")
    return parse_toml(text, "twomass/defaults.toml", "defaults")


def _merge(base: dict[str, Any], over: Mapping[str, Any], path: str = "") -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        where = f"{path}{key}"
        if key not in base and not (path == "sim." and key in TWIN_FROM_MODEL) and where not in optional_keys():
            raise ConfigError(f"config: unknown key '{where}'")
        if isinstance(base.get(key), dict):
            if not isinstance(value, dict):
                raise ConfigError(f"config: '{where}' must be a table")
            if where == "sim.plant":  # partial table: keys are checked against [plant]
                out[key] = {**base[key], **value}
            else:
                out[key] = _merge(base[key], value, where + ".")
        else:
            if isinstance(value, dict):
                raise ConfigError(f"config: '{where}' must be a value, not a table")
            out[key] = value
    return out


def _coerce(value: Any, hint: Any, where: str) -> Any:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):  # an optional field: the type beside None
        (hint,) = (a for a in typing.get_args(hint) if a is not type(None))
    origin = typing.get_origin(hint)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config: '{where}' must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"config: '{where}' must be finite, got {value}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):  # no floats: 1.0 is not an integer here
            raise ConfigError(f"config: '{where}' must be an integer, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config: '{where}' must be a list, got {value!r}")
        (item,) = {a for a in typing.get_args(hint) if a is not Ellipsis}
        return tuple(_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value))
    raise TypeError(f"unsupported type {hint!r} for {where}")  # programming error


def _build(cls: type, data: Mapping[str, Any], path: str) -> Any:
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name == "sources":
            continue
        where = f"{path}{f.name}"
        if f.name not in data:
            if f.metadata.get("optional"):
                kwargs[f.name] = None
                continue
            raise ConfigError(f"config: missing key '{where}'")
        value = data[f.name]
        hint = hints[f.name]
        partial = f.metadata.get("partial")
        coerce = f.metadata.get("coerce")
        if coerce is not None:
            kwargs[f.name] = coerce(value, where)
        elif partial is not None:
            kwargs[f.name] = _build_partial(partial, value, where)
        elif isinstance(hint, type) and dataclasses.is_dataclass(hint):
            kwargs[f.name] = _build(hint, value, where + ".")
        else:
            value = _coerce(value, hint, where)
            for check in f.metadata.get("checks", ()):
                problem = check(value)
                if problem:
                    raise ConfigError(f"config: '{where}' {problem}, got {_show(value)}")
            kwargs[f.name] = value
    return cls(**kwargs)


def _build_partial(cls: type, data: Mapping[str, Any], path: str) -> Mapping[str, float]:
    """A table whose keys are a subset of ``cls``'s fields (e.g. ``[sim.plant]``)."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    out: dict[str, float] = {}
    for key, value in data.items():
        where = f"{path}.{key}"
        if key not in names:
            raise ConfigError(f"config: unknown key '{where}'")
        coerced = _coerce(value, hints[key], where)
        for check in names[key].metadata.get("checks", ()):
            problem = check(coerced)
            if problem:
                raise ConfigError(f"config: '{where}' {problem}, got {_show(coerced)}")
        out[key] = coerced
    return dict(sorted(out.items()))


def _show(value: Any) -> str:
    return repr(list(value)) if isinstance(value, tuple) else repr(value)


def load_config(paths: Iterable[str | Path] = (), overrides: Mapping[str, Any] | None = None) -> Config:
    """Load the defaults, then each TOML file of ``paths`` in order, then ``overrides``.

    Parameters
    ----------
    paths : iterable of path-like
        TOML files; later files override earlier ones.
    overrides : mapping, optional
        A nested dict applied last (same shape as the TOML), e.g. from tests.

    Raises
    ------
    ConfigError
        On a missing or malformed file, an unknown key, a wrong type, a
        non-finite value or a value outside its range; the message names the key.
    """
    data = _defaults()
    sources = []
    given_tables: list[Mapping[str, Any]] = []
    for given in paths:
        p = Path(given)
        user = read_toml(p)
        data = _merge(data, user)
        sources.append(str(p))
        given_tables.append(user)
    if overrides:
        data = _merge(data, overrides)
        given_tables.append(dict(overrides))
    _choose_gain_rule(data, given_tables)
    for key, table in TWIN_FROM_MODEL.items():  # the twin is the model unless [sim] says otherwise
        data["sim"].setdefault(key, data[table][key])
    cfg = _build(Config, data, "")
    return dataclasses.replace(cfg, sources=tuple(sources))


def _choose_gain_rule(data: dict[str, Any], given: Iterable[Mapping[str, Any]]) -> None:
    """``[design.fo]``: a ``kpil_gain`` the user gives switches the defaults' ``crossover_rad_s`` rule off;
    giving both is an error (one says the gain, the other how to solve for it)."""
    said: set[str] = set()
    for table in given:
        fo = table.get("design", {}).get("fo", {}) if isinstance(table.get("design"), Mapping) else {}
        said.update(k for k in ("kpil_gain", "crossover_rad_s") if isinstance(fo, Mapping) and k in fo)
    if said == {"kpil_gain", "crossover_rad_s"}:
        raise ConfigError("config: 'design.fo.kpil_gain' and 'design.fo.crossover_rad_s' are both set: kpil_gain is a literal "
                          "gain, crossover_rad_s the rule that solves for it; set one")
    if "kpil_gain" in said:
        data["design"]["fo"].pop("crossover_rad_s", None)


def default_config() -> Config:
    """The paper's parameters and the documented defaults."""
    return load_config()

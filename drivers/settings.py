"""Typed, validated configuration sections built from TOML tables.

A section is a frozen dataclass with a docstring; its fields' type hints say what a value may be
and each field's metadata bounds and documents it (``spec(default, min=..., max=..., unit=...,
help=...)``). ``parse_section`` turns a TOML table into the dataclass, rejecting unknown keys,
wrong types and out-of-range values with a one-line ``ConfigError`` that names the key
(``learning.s[1]: must be <= 1, got 1.5``). ``to_toml`` goes the other way: a section (and its
subsections) as commented TOML, one comment line per key with its help, unit and range, which
``parse_section`` reads back to an equal section. ``malc config`` prints it.

Part of the driver contract: a driver declares its own settings type with these tools (its
``[driver.<table>]``), so config knowledge stays next to the code that uses it; the runtime's
sections (``runtime.config``) are built with the same tools. Imports nothing of ``runtime``.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import functools
import json
import types
import typing
from collections.abc import Collection, Mapping
from typing import TYPE_CHECKING, Any, Literal, TypeVar, get_args, get_origin, get_type_hints

from drivers.errors import ConfigError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")
MAX_INT = 2**53  # every integer a float (and JSON) carries exactly


def spec(
    default: Any = dataclasses.MISSING,
    *,
    min: float | None = None,  # noqa: A002 - reads naturally at the call site
    max: float | None = None,  # noqa: A002
    exclusive_min: bool = False,
    length: int | None = None,
    unit: str = "",
    help: str = "",  # noqa: A002
    per_joint: bool = False,
    path: bool = False,
) -> Any:
    """A dataclass field with validation metadata and its documentation.

    ``unit`` is the SI unit of the value (``"rad/s"``; empty for a count, a name or a ratio) and
    ``help`` one line saying what the key does. ``per_joint`` marks a list with one entry per
    joint (its length is the user of the section's to check; ``to_toml`` says so in the key's
    comment). ``path`` marks a file the config names: a relative one is relative to the config
    file's folder (the runtime resolves it when it loads the file; ``path_keys``). List and dict
    defaults are copied per instance.
    """
    meta = {
        "per_joint": per_joint,
        "path": path,
        "min": min,
        "max": max,
        "exclusive_min": exclusive_min,
        "length": length,
        "unit": unit,
        "help": help,
    }
    if isinstance(default, list | dict):
        return dataclasses.field(
            default_factory=functools.partial(copy.deepcopy, default), metadata=meta
        )
    return dataclasses.field(default=default, metadata=meta)


def path_keys(cls: type[Any]) -> list[tuple[str, ...]]:
    """The keys of section ``cls`` (its subsections' included) declared ``spec(path=True)``,
    each as its path of field names: ``[("urdf",)]``."""
    found: list[tuple[str, ...]] = []
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        inner = hints.get(f.name)
        if isinstance(inner, type) and dataclasses.is_dataclass(inner):
            found += [(f.name, *rest) for rest in path_keys(inner)]
        elif f.metadata.get("path"):
            found.append((f.name,))
    return found


def parse_section(cls: type[T], data: Any, where: str) -> T:
    """Validate ``data`` (a TOML table) against the dataclass ``cls``."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: must be a table, got {_kind(data)}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(k for k in data if k not in fields)
    if unknown:
        raise ConfigError(unknown_key(where, unknown[0], fields))
    values: dict[str, Any] = {}
    for key, raw in data.items():
        values[key] = _convert(hints[key], raw, _join(where, key), fields[key].metadata)
    for name, f in fields.items():
        if name not in values and f.default is dataclasses.MISSING and (
            f.default_factory is dataclasses.MISSING
        ):
            raise ConfigError(f"{_join(where, name)}: missing")
    return cls(**values)


def unknown_key(where: str, key: str, known: Collection[str]) -> str:
    """The one-line error for ``key``, not one of ``known`` in section ``where``: the nearest
    known key first when there is one close enough to be a typo (``difflib``), then them all."""
    near = difflib.get_close_matches(key, list(known), n=1, cutoff=0.6)
    if not near:
        # A key in another case, or a dash for an underscore, is a typo too.
        near = [k for k in known if k.lower().replace("-", "_") == key.lower().replace("-", "_")]
    hint = f"; did you mean {_join(where, near[0])}?" if near else ""
    return f"{_join(where, key)}: unknown key{hint} (known: {', '.join(sorted(known))})"


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _kind(value: Any) -> str:
    return {
        bool: "a boolean",
        int: "an integer",
        float: "a number",
        str: "a string",
        list: "a list",
        dict: "a table",
    }.get(type(value), type(value).__name__)


def _convert(hint: Any, raw: Any, where: str, meta: Any) -> Any:
    origin = get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in get_args(hint) if a is not type(None)]
        if raw is None and len(options) < len(get_args(hint)):
            return None
        errors = []
        for option in options:
            try:
                return _convert(option, raw, where, meta)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0])
    if origin is Literal:
        choices = get_args(hint)
        if raw not in choices:
            raise ConfigError(
                f"{where}: must be one of {', '.join(repr(c) for c in choices)}, got {raw!r}"
            )
        return raw
    if origin is dict:
        if not isinstance(raw, dict):
            raise ConfigError(f"{where}: must be a table, got {_kind(raw)}")
        value_hint = get_args(hint)[1]
        return {str(k): _convert(value_hint, v, f"{where}.{k}", meta) for k, v in raw.items()}
    if origin in (list, tuple):
        if not isinstance(raw, list):
            raise ConfigError(f"{where}: must be a list, got {_kind(raw)}")
        length = meta.get("length") if meta else None
        if length is not None and len(raw) != length:
            raise ConfigError(f"{where}: must have {length} entries, got {len(raw)}")
        (item,) = get_args(hint)[:1]
        inner_meta = {k: v for k, v in (meta or {}).items() if k != "length"}
        items = [_convert(item, x, f"{where}[{i}]", inner_meta) for i, x in enumerate(raw)]
        return items if origin is list else tuple(items)
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return parse_section(hint, raw, where)
    if hint is bool:
        if not isinstance(raw, bool):
            raise ConfigError(f"{where}: must be true or false, got {_kind(raw)}")
        return raw
    if hint is int:
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise ConfigError(f"{where}: must be an integer, got {_kind(raw)}")
        if abs(raw) > MAX_INT:
            raise ConfigError(f"{where}: must be within +-{MAX_INT}, got an integer that large")
        return _bounded(raw, where, meta)
    if hint is float:
        if isinstance(raw, bool) or not isinstance(raw, int | float):
            raise ConfigError(f"{where}: must be a number, got {_kind(raw)}")
        if isinstance(raw, int) and abs(raw) > MAX_INT:
            raise ConfigError(f"{where}: must be a number of sane size, got an integer that large")
        if raw != raw or raw in (float("inf"), float("-inf")):
            raise ConfigError(f"{where}: must be finite, got {raw}")
        return _bounded(float(raw), where, meta)
    if hint is str:
        if not isinstance(raw, str):
            raise ConfigError(f"{where}: must be a string, got {_kind(raw)}")
        if "\x00" in raw:
            # Paths and names go to the operating system, which cannot take a NUL byte.
            raise ConfigError(f"{where}: must not contain a NUL byte")
        return raw
    if hint is Any:
        return raw
    raise TypeError(f"unsupported config type {hint!r} at {where}")


def _bounded(value: float, where: str, meta: Any) -> Any:
    lo = meta.get("min") if meta else None
    hi = meta.get("max") if meta else None
    if lo is not None:
        if meta.get("exclusive_min") and not value > lo:
            raise ConfigError(f"{where}: must be > {lo}, got {value}")
        if value < lo:
            raise ConfigError(f"{where}: must be >= {lo}, got {value}")
    if hi is not None and value > hi:
        raise ConfigError(f"{where}: must be <= {hi}, got {value}")
    return value


# -- back to TOML ------------------------------------------------------------------------------


def describe(
    f: dataclasses.Field[Any], hint: Any, *, per_joint: bool = False, default: Any = None
) -> str:
    """One line documenting field ``f``: its help, then unit, range, shape and (when ``default``
    is given) the default value, in parentheses."""
    meta = f.metadata
    text = meta.get("help", "")
    notes = [meta["unit"]] if meta.get("unit") else []
    lo, hi = meta.get("min"), meta.get("max")
    if lo is not None and hi is not None:
        notes.append(f"{_number(lo)} < x <= {_number(hi)}" if meta.get("exclusive_min")
                     else f"{_number(lo)} .. {_number(hi)}")
    elif lo is not None:
        notes.append(f"> {_number(lo)}" if meta.get("exclusive_min") else f">= {_number(lo)}")
    elif hi is not None:
        notes.append(f"<= {_number(hi)}")
    choices = _choices(hint)
    if choices and not all(str(c) in text for c in choices):
        notes.append(" | ".join(json.dumps(c) for c in choices))
    if per_joint:
        notes.append("one per joint")
    if default is not None:
        notes.append(f"default {toml_value(default)}")
    return f"{text} ({'; '.join(notes)})" if notes else text


def to_toml(
    section: DataclassInstance,
    where: str = "",
    *,
    per_joint: Mapping[str, Collection[str]] | None = None,
    defaults: DataclassInstance | None = None,
    exclude: Collection[str] = (),
) -> str:
    """``section`` and its subsections as TOML tables, every key under a comment line.

    ``where`` is the section's dotted name (empty for the document's root), ``per_joint`` maps a
    dotted section to its keys that take one entry per joint, ``defaults`` is the same section
    with default values: a key whose value differs says its default in its comment. ``exclude``
    names root fields that are not keys. ``parse_section`` reads the text back to an equal
    section.
    """
    per_joint = per_joint or {}
    hints = get_type_hints(type(section))
    keys, tables = [], []
    for f in dataclasses.fields(section):
        if f.name in exclude:
            continue
        value = getattr(section, f.name)
        default = getattr(defaults, f.name) if defaults is not None else None
        path = _join(where, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            tables.append(to_toml(value, path, per_joint=per_joint, defaults=default))
            continue
        comment = describe(
            f,
            hints[f.name],
            per_joint=f.name in per_joint.get(where, ()) or bool(f.metadata.get("per_joint")),
            default=default if defaults is not None and value != default else None,
        )
        keys.append(f"# {comment}\n{f.name} = {toml_value(value)}")
    head = []
    if where:
        doc = (type(section).__doc__ or "").strip().split("\n\n")[0].replace("``", "`")
        head = [f"[{where}]"] + [f"# {line.strip()}" for line in doc.splitlines() if line.strip()]
    body = "\n".join(head + keys)
    return "\n\n".join(part for part in [body] + tables if part)


def _choices(hint: Any) -> tuple[Any, ...]:
    if get_origin(hint) is Literal:
        return get_args(hint)
    return ()


def _number(x: float) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def toml_value(value: Any) -> str:
    """A TOML value that parses back to ``value`` exactly."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # shortest text that round-trips; always has a '.' or an exponent
    if isinstance(value, str):
        # JSON's escapes are TOML's; DEL is a control character TOML wants escaped too.
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(v)}" for k, v in value.items()) + "}"
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return toml_value(dataclasses.asdict(value))  # a table in a list: an inline table
    raise TypeError(f"no TOML form for {value!r}")

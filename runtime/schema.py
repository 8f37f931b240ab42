"""Typed JSON records and the JSON Schemas generated from them.

A record is a dataclass whose fields carry their JSON Schema in ``dataclasses.field`` metadata
(``schema_field``: the value's schema, a description in the field's words, its unit, and whether
every message has it) and a ``SCHEMA_NAME`` class variable. From those fields this module makes:

- ``json_schema(cls)``: the record's JSON Schema (draft 2020-12), its title ``SCHEMA_NAME``, its
  description the first paragraph of the class docstring;
- ``schema_text(cls)``: that schema as the text shipped in ``runtime/logs/schemas`` (one
  property per line, so a diff of a schema reads as a diff of fields). ``python -m
  runtime.logs.records`` writes every shipped ``malc.*`` file from it, and a test checks each
  file equals it byte for byte;
- ``json_encoder(cls)``: a function taking exactly the record's fields as keyword arguments and
  returning the message's JSON bytes, keys in field order. The log writer builds five messages
  per tick at 1 kHz; building a dataclass per message costs about three times a dict literal,
  so the encoder is generated as that literal (``exec``, as ``dataclasses`` makes ``__init__``).
  A field missing or extra at the call is a ``TypeError``, so the writer emits exactly the
  type's fields;
- ``json_decoder(cls)``: a function making the record from a decoded message, field by field.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from typing import Any

import orjson

_NO_DEFAULT: Any = dataclasses.MISSING


def schema_field(
    schema: dict[str, Any],
    description: str,
    *,
    unit: str | None = None,
    required: bool = True,
    default: Any = _NO_DEFAULT,
) -> Any:
    """A record field: ``schema`` its JSON Schema, ``description`` what it is (the schema's
    description reads ``"<description>, <unit>"``); a field not ``required`` may be missing
    from a message, and reads as ``default`` then."""
    meta = {"schema": schema, "description": description, "unit": unit, "required": required}
    if default is _NO_DEFAULT:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def described(f: dataclasses.Field) -> str:
    """The schema description of field ``f``: its description and, after a comma, its unit."""
    unit = f.metadata["unit"]
    return f.metadata["description"] if unit is None else f"{f.metadata['description']}, {unit}"


def field_names(cls: type) -> tuple[str, ...]:
    """The record's fields in order: the keys of its messages."""
    return tuple(f.name for f in dataclasses.fields(cls))


def _summary_line(cls: type) -> str:
    paragraph = (cls.__doc__ or "").strip().split("\n\n")[0]
    return " ".join(line.strip() for line in paragraph.splitlines()).rstrip(".")


def json_schema(cls: type) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of the messages of record type ``cls``."""
    fields = dataclasses.fields(cls)
    return {
        "title": cls.SCHEMA_NAME,  # type: ignore[attr-defined]
        "description": _summary_line(cls),
        "type": "object",
        "properties": {
            f.name: {**f.metadata["schema"], "description": described(f)} for f in fields
        },
        "required": [f.name for f in fields if f.metadata["required"]],
    }


def schema_text(cls: type) -> str:
    """``json_schema(cls)`` as the shipped file's text: one property per line."""
    schema = json_schema(cls)
    props = ",\n".join(
        f"    {json.dumps(name)}: {json.dumps(value, ensure_ascii=False)}"
        for name, value in schema["properties"].items()
    )
    head = ",\n".join(
        f"  {json.dumps(k)}: {json.dumps(schema[k])}" for k in ("title", "description", "type")
    )
    required = json.dumps(schema["required"])
    return (f"{{\n{head},\n  \"properties\": {{\n{props}\n  }},\n"
            f"  \"required\": {required}\n}}\n")


def json_encoder(cls: type) -> Callable[..., bytes]:
    """``encode(**fields) -> bytes``: a message of ``cls`` as JSON, keys in field order (module
    docstring). orjson writes floats in shortest round-trip form and non-finite ones as null."""
    names = field_names(cls)
    for name in names:
        if not name.isidentifier():
            raise ValueError(f"{cls.__name__}: field {name!r} is not an identifier")
    body = ", ".join(f"{name!r}: {name}" for name in names)
    source = f"def encode(*, {', '.join(names)}):\n    return _dumps({{{body}}})\n"
    namespace: dict[str, Any] = {"_dumps": orjson.dumps}
    exec(source, namespace)  # noqa: S102 - the source is made of the record's own field names
    encode: Callable[..., bytes] = namespace["encode"]
    encode.__qualname__ = f"{cls.__name__}.encode"
    encode.__doc__ = f"A {cls.SCHEMA_NAME} message as JSON bytes."  # type: ignore[attr-defined]
    return encode


def json_decoder(cls: type) -> Callable[[Any], Any]:
    """``decode(message) -> cls``: a decoded JSON message (a dict) as a record, its fields by
    name. A field that is not required reads as its default when missing; a required one
    missing is a ``ValueError`` naming it. Keys the record does not have are ignored (a later
    malc's additions)."""
    fields = dataclasses.fields(cls)
    args = []
    for f in fields:
        if f.metadata["required"]:
            args.append(f"{f.name}=message[{f.name!r}]")
        else:
            args.append(f"{f.name}=message.get({f.name!r}, _defaults[{f.name!r}])")
    title: str = cls.SCHEMA_NAME  # type: ignore[attr-defined]
    source = (
        "def decode(message):\n"
        "    try:\n"
        f"        return _cls({', '.join(args)})\n"
        "    except KeyError as exc:\n"
        f"        raise ValueError(f{title + ' message without {exc}'!r}) from None\n"
    )
    defaults = {f.name: f.default for f in fields if f.default is not dataclasses.MISSING}
    namespace: dict[str, Any] = {"_cls": cls, "_defaults": defaults}
    exec(source, namespace)  # noqa: S102 - the source is made of the record's own field names
    decode: Callable[[Any], Any] = namespace["decode"]
    decode.__qualname__ = f"{cls.__name__}.decode"
    decode.__doc__ = f"A decoded {title} message as a {cls.__name__}."
    return decode

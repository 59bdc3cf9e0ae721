"""Generate the shot-config reference (``docs/config-reference.md``) from the schema.

Every field of :class:`leafpipe.config.Shot` and its sections is listed with its key path, type,
default and description. A test regenerates it and fails when the committed file has drifted.
"""

from __future__ import annotations

import types

import json
import typing

from pydantic import BaseModel
from pydantic_core import PydanticUndefined

from leafpipe.config.base import StrictModel


def _type_name(ann) -> str:
    origin = typing.get_origin(ann)
    args = typing.get_args(ann)
    if origin is typing.Literal:
        return " \\| ".join(repr(a) for a in args)
    if origin is typing.Annotated:
        base, *meta = args
        text = _type_name(base)
        bounds = []
        for m in meta:
            for attr, op in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
                v = getattr(m, attr, None)
                if v is not None:
                    bounds.append(f"{op} {v}")
            for mm in getattr(m, "metadata", []) or []:
                for attr, op in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
                    v = getattr(mm, attr, None)
                    if v is not None:
                        bounds.append(f"{op} {v}")
        return f"{text} ({', '.join(bounds)})" if bounds else text
    if origin in (typing.Union, types.UnionType):
        return " \\| ".join(_type_name(a) for a in args)
    if origin in (list, tuple):
        if origin is tuple and args and args[-1] is not Ellipsis:
            return "[" + ", ".join(_type_name(a) for a in args) + "]"
        return f"list of {_type_name(args[0])}" if args else "list"
    if isinstance(ann, type):
        if issubclass(ann, BaseModel):
            return "mapping"
        return {"int": "int", "float": "float", "str": "string", "bool": "bool", "NoneType": "null"}.get(
            ann.__name__, ann.__name__)
    return str(ann)


def _default(field) -> str:
    if field.is_required():
        return "required"
    if field.default_factory is not None:
        value = field.default_factory()
    else:
        value = field.default
    if value is PydanticUndefined:
        return "required"
    if isinstance(value, BaseModel):
        return "(section)"
    if isinstance(value, list) and value and isinstance(value[0], BaseModel):
        value = [v.model_dump(mode="json") for v in value]
    return "`" + json.dumps(value) + "`"


def _constraints(field) -> str:
    parts = []
    for m in field.metadata:
        for attr, op in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<="), ("min_length", "min items"),
                         ("max_length", "max items"), ("pattern", "pattern")):
            v = getattr(m, attr, None)
            if v is not None:
                parts.append(f"{op} {v}")
    return (" (" + ", ".join(parts) + ")") if parts else ""


def _submodel(ann):
    if isinstance(ann, type) and issubclass(ann, StrictModel):
        return ann, False
    origin = typing.get_origin(ann)
    for a in typing.get_args(ann):
        m, _ = _submodel(a)
        if m is not None:
            return m, origin is list
    return None, False


def _walk(model, prefix: str, rows: list, sections: list):
    for name, field in model.model_fields.items():
        key = f"{prefix}{name}"
        sub, is_list = _submodel(field.annotation)
        type_name = _type_name(field.annotation) + _constraints(field)
        if sub is not None:
            type_name = "list of mapping" if is_list else "mapping"
        rows.append((key, type_name, _default(field), (field.description or "").replace("|", "\\|")))
        if sub is not None:
            _walk(sub, key + ("[].") if is_list else key + ".", rows, sections)


def generate() -> str:
    """The Markdown reference of every shot field."""
    from leafpipe.config import SCHEMA_VERSION, Shot

    rows: list = []
    _walk(Shot, "", rows, [])
    out = [
        "# Shot config reference",
        "",
        f"Generated from the schema by `leafpipe docs` (schema version {SCHEMA_VERSION}); do not edit by hand.",
        "Unknown keys are errors. Key paths of list items are written `key[].field`; on the command",
        "line, override any field with `-D key.path=value` (list items by index: `-D emitters.0.weight=2`).",
        "",
        "| key | type | default | description |",
        "|---|---|---|---|",
    ]
    out += [f"| `{k}` | {t} | {d} | {desc} |" for k, t, d, desc in rows]
    return "\n".join(out + _versions()) + "\n"


def _versions() -> list[str]:
    """The section on schema versions: each upgrade and each key that left the schema."""
    from leafpipe.config.versions import REMOVED_KEYS, SCHEMA_VERSION, history

    out = ["", "## Schema versions", "",
           f"A file of an older version loads, upgraded on loading to version {SCHEMA_VERSION}; a newer version "
           "is refused.", "", "| upgrade | what it does |", "|---|---|"]
    out += [f"| {v} → {v + 1} | {doc} |" for v, doc in history()]
    out += ["", "Keys that left the schema (refused in a file of that version or later, with what replaced them):", ""]
    out += [f"- `{k.dotted}` (removed in version {k.version}): {k.replaced_by}." for k in REMOVED_KEYS]
    return out

"""The project's one schema mechanism: configuration dataclasses whose fields carry their range,
unit and description (`Annotated[type, spec(...)]`), validated by pydantic in strict mode, with one
wording of errors (a file, a section, a field, its value and what was expected; "did you mean").
The run configuration (hil.config), drive descriptions (hil.drives), gains files
(controller_rt.laws.gains_file) and campaigns (hil.experiments.campaigns) all use it.
"""
from __future__ import annotations

import difflib
import functools
import types
import typing
from dataclasses import MISSING, fields, is_dataclass
from typing import Annotated

from pydantic import AfterValidator, ConfigDict, Field, TypeAdapter, ValidationError, create_model

from hil.errors import ConfigError

# a schema's section name in messages ("bus.bitrate: ..."); "" for none (the run configuration)
SECTIONS: dict = {}


def spec(unit: str = "", desc: str = "", **constraints):
    """The pydantic field metadata of one configuration field: its range, unit and description."""
    extra = {"unit": unit} if unit else None
    return Field(description=desc, json_schema_extra=extra, **constraints)


def unknown_field_message(name, known) -> str:
    """The project's one wording of an unknown field (run configuration, drive description, gains
    file, campaign), with a "did you mean" where a known one is close (difflib)."""
    close = difflib.get_close_matches(str(name), list(known), n=1)
    return f"unknown field (did you mean {close[0]!r}?)" if close else f"unknown field (known: {', '.join(known)})"


def key_of(loc) -> str:
    """A field's place as every message of the project writes it: `bus.bitrate`, `node_ids[1]`,
    `axes.controller[0]` (pydantic's error location: names, and list positions as ints)."""
    return "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in loc).lstrip(".")


def bad_value_message(value, expected: str) -> str:
    """The project's one wording of a bad value, `VALUE: what was expected`; a tuple shown as the
    JSON or TOML list it was read from."""
    return f"{(list(value) if isinstance(value, tuple) else value)!r}: {expected}"


def check(schema, data, required: tuple[str, ...] = (), where: str = "", section: str | None = None) -> dict:
    """Validate `data` (a dict) against a configuration dataclass: a ConfigError naming each bad
    field, its value and what was expected; an unknown field with a "did you mean". `where` (a file)
    goes in front of the message, `section` (default: the schema's, e.g. bus) in front of each field.
    Returns the given fields, validated (a nested dataclass's table as its instance)."""
    if section is None:
        section = SECTIONS.get(schema, schema.__name__)
    lead = f"{where}: " if where else ""
    if not isinstance(data, dict):
        raise ConfigError(f"{lead}{section or schema.__name__}: expected an object of fields, "
                          f"got {type(data).__name__}")
    problems = []
    data = _tuples(schema, data)
    try:
        model = adapter(schema).validate_python(data)
    except ValidationError as exc:
        errors = exc.errors()
        for err in errors:
            if err["type"] == "too_short" and any(e["loc"][:len(err["loc"])] == err["loc"] != e["loc"] for e in errors):
                continue  # pydantic counts a tuple's items after dropping the bad ones, named already
            loc = key_of(err["loc"])
            if err["type"] == "extra_forbidden":
                problems.append(f"{loc}: {unknown_field_message(err['loc'][-1], _known(schema, err['loc'][:-1]))}")
            else:
                problems.append(f"{loc}: {bad_value_message(err.get('input'), err['msg'])}")
    problems += [f"{name}: missing (the file must say it)" for name in required if name not in data]
    if problems:
        raise ConfigError(lead + "; ".join(f"{section}.{p}" if section else p for p in problems))
    return {k: getattr(model, k) for k in data}


def _parts(tp) -> tuple:
    """The alternatives of a union (X | None), or the type alone."""
    return typing.get_args(tp) if typing.get_origin(tp) in (typing.Union, types.UnionType) else (tp,)


@functools.cache
def _hints(schema) -> dict:
    """A dataclass's field types, resolved once (its annotations are strings to evaluate)."""
    return typing.get_type_hints(schema)


def _known(schema, loc: tuple) -> list[str]:
    """The field names of the (nested) dataclass at `loc`."""
    for name in loc:
        schema = next(t for t in _parts(_hints(schema)[name]) if is_dataclass(t))
    return [f.name for f in fields(schema)]


def _tuples(schema, data: dict) -> dict:
    """JSON and TOML have no tuples: a list where the field is a tuple (or None) is taken as one."""
    hints = _hints(schema)
    return {k: tuple(v) if isinstance(v, list) and any(typing.get_origin(t) is tuple for t in _parts(hints.get(k)))
            else v for k, v in data.items()}


def _nested(tp):
    """A field's type with a dataclass in it (FactorGroup | None) as that dataclass's strict model,
    made an instance once valid: strict pydantic takes a dataclass only as an instance, not a table."""
    if typing.get_origin(tp) is Annotated:
        return Annotated[(_nested(tp.__origin__), *tp.__metadata__)]
    if is_dataclass(tp):
        return Annotated[_model(tp), AfterValidator(lambda m: tp(**dict(m)))]
    parts = _parts(tp)
    if not any(map(is_dataclass, parts)):
        return tp
    return typing.Union[tuple(map(_nested, parts))]  # noqa: UP007 - built at run time from a tuple


@functools.cache
def _model(schema) -> type:
    """A strict pydantic model with the dataclass's fields (their Annotated types, defaults)."""
    hints = typing.get_type_hints(schema, include_extras=True)
    default = {f.name: f.default if f.default is not MISSING else f.default_factory() for f in fields(schema)}
    return create_model(f"{schema.__name__}Schema", __config__=ConfigDict(extra="forbid", strict=True),
                        **{name: (_nested(hints[name]), value) for name, value in default.items()})


@functools.cache
def adapter(schema) -> TypeAdapter:
    return TypeAdapter(_model(schema))

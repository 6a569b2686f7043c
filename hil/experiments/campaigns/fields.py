"""The value types of the campaign tables (schema.py): strict pydantic types with the checks of
ours a type cannot say, and pydantic's errors as one line that names each key."""
from __future__ import annotations

import functools
import json
import re
from pathlib import Path
from typing import Annotated

from pydantic import AfterValidator, Field, ValidationError
from pydantic_core import PydanticCustomError

from hil.config import BusConfig
from hil.errors import BusError, ConfigError
from hil.experiments.campaigns.cases import fault_specs
from hil.schema import bad_value_message, key_of, spec, unknown_field_message

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")
WHERE_KEYS = ("controller", "contour", "set", "period", "pipeline", "gains", "plant")


def fail(message: str, *at: str | int) -> PydanticCustomError:
    """An error of ours; `at` is the rest of the key below the value being validated."""
    return PydanticCustomError("campaign", message, {"at": list(at)})


def _ours(check):
    """An AfterValidator from a check of the project's (its ConfigError or BusError, as the message)."""
    def validate(value):
        try:
            check(value)
        except (ConfigError, BusError) as exc:
            raise fail(str(exc)) from None
        return value
    return AfterValidator(validate)


def known(data, keys, unknown: str = ""):
    """A table whose keys are all in `keys` (None: any); an unknown key gets a "did you mean"."""
    if not isinstance(data, dict):
        raise fail(f"must be a table, not {type(data).__name__}")
    for k in data if keys is not None else ():
        if k not in keys:
            raise fail(unknown or unknown_field_message(k, keys), k)
    return data


def _not_nan(value: float) -> None:
    if value != value:
        raise ConfigError("NaN is not allowed")


def number(unit: str = "", desc: str = "", **constraints):
    """A float; strict, so a TOML integer is one and a bool is not."""
    return Annotated[float, spec(unit, desc, **constraints), _ours(_not_nan)]


def one_of(values: tuple):
    """Membership by equality and type (a strict Literal[1, 2, 3] would take true and 1.0)."""
    def check(value) -> None:
        if value not in values:
            raise ConfigError(bad_value_message(value, f"should be one of {', '.join(map(str, values))}"))
    return _ours(check)


def _name(value: str) -> None:
    if not NAME_RE.match(value):
        raise ConfigError(f"{value!r}: use letters, digits and . _ + - only")


def distinct(values: list, empty: bool = False, unique: bool = True) -> tuple:
    """An axis: a non-empty list (a tuple once checked) without a value twice."""
    if not values and not empty:
        raise fail("must not be empty")
    seen = set()
    for i, v in enumerate(values):
        label = getattr(v, "label", getattr(v, "name", v))  # Gains by label, Plant by name
        marker = json.dumps(label, sort_keys=True, default=str)
        if unique and marker in seen:
            raise fail(f"{label!r} appears twice", i)
        seen.add(marker)
    return tuple(values)


def axis(item, **kw):
    return Annotated[list[item], AfterValidator(functools.partial(distinct, **kw))]


def _ordered(value: list) -> tuple[float, float]:
    if value[1] < value[0]:
        raise fail(f"low {value[0]:g} is above high {value[1]:g}")
    return value[0], value[1]


def _between_processes(spec: str) -> None:
    if BusConfig.parse(spec).interface == "virtual":
        raise BusError("virtual works inside one process only; use udp_multicast or socketcan")


def _fmu(value: str, info) -> str:
    path = Path(value) if Path(value).is_absolute() else (info.context["base"] / value).resolve()
    if not path.exists():
        raise fail(f"{str(path)!r} does not exist")
    return str(path)


def _where(table: dict) -> dict[str, list]:
    known(table, WHERE_KEYS)
    return {axis: values if isinstance(values, list) else [values] for axis, values in table.items()}


Name = Annotated[str, _ours(_name)]
Range = Annotated[list[number(ge=0)], Field(min_length=2, max_length=2), AfterValidator(_ordered)]  # [low, high]
Fault = Annotated[str, _ours(fault_specs)]
Interface = Annotated[str, _ours(_between_processes)]  # a bus the plant and controller processes share
Fmu = Annotated[str, AfterValidator(_fmu)]  # made absolute against the campaign file's directory
Where = Annotated[dict, AfterValidator(_where)]


def problems(exc: ValidationError) -> str:
    """pydantic's errors as one line: `key: problem; key: problem`."""
    out = []
    for err in exc.errors():
        value, kind = err.get("input"), err["type"]
        loc = [*err["loc"], *(err.get("ctx") or {}).get("at", ())]
        key = key_of(loc)
        message = {"campaign": err["msg"], "missing": "missing",
                   "list_type": f"must be a list (e.g. [{value!r}]), not {type(value).__name__}",
                   "dict_type": f"must be a table, not {type(value).__name__}"}.get(kind)
        message = message or bad_value_message(value, err["msg"])
        out.append(f"{key}: {message}" if key else message)
    return "; ".join(out)

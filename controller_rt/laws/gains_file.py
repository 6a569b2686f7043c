"""Gains files: the gains of one law for one period, as `hil tune` writes them (TOML, version 1)::

    version = 1
    controller = "dcarc"
    period_s = 0.001
    [gains]              # any field of the law's gains dataclass (gains.py); the rest: the paper's
    Lambda = [40.0, 12.0]
    Ks = [60.0, 36.0]

Any other table ([design], [[margins]]: what `hil tune` designed and the margins it found) and
the comments are for the reader; `load_gains` reads version, controller, period_s and [gains].
`write_gains` writes every field of the dataclass, so a file says all the gains it runs with.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import tomllib

from hil.errors import ConfigError

from .gains import ArcGains, DcarcGains, PidGains

GAINS_VERSION = 1
GAINS_CLASSES = {"pid": PidGains, "arc": ArcGains, "dcarc": DcarcGains}


def gains_from_table(where: str, controller: str, table: dict):
    cls = GAINS_CLASSES[controller]
    base = cls()
    names = {f.name: f for f in dataclasses.fields(cls)}
    values = {}
    for key, value in table.items():
        if key not in names:
            raise ConfigError(f"{where}: {controller} has no gain {key!r} (gains: {', '.join(names)})")
        default = getattr(base, key)
        if isinstance(default, tuple):
            if not isinstance(value, list) or len(value) != len(default) or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
                raise ConfigError(f"{where}: {key} = {value!r} must be a list of {len(default)} numbers")
            values[key] = tuple(float(v) for v in value)
        else:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{where}: {key} = {value!r} must be a number")
            values[key] = float(value)
        if not all(math.isfinite(v) for v in (values[key] if isinstance(default, tuple) else (values[key],))):
            raise ConfigError(f"{where}: {key} = {value!r} must be finite")
    gains = dataclasses.replace(base, **values)
    _check_signs(where, gains)
    return gains


def _check_signs(where: str, gains) -> None:
    """Gains the laws are derived for: Kp, Ki, Kd, Lambda, Ks, K_eps, Ka, sf_gain > 0 (Lambda, Ks,
    K_eps p.d., (18), (25), (30)), Gamma >= 0 (14), theta_min <= theta_hat_0 <= theta_max (12)."""
    for key in ("Kp", "Ki", "Kd", "Lambda", "Ks", "K_eps", "Ka", "sf_gain"):
        value = getattr(gains, key, None)
        if value is not None and not all(v > 0 for v in (value if isinstance(value, tuple) else (value,))):
            raise ConfigError(f"{where}: {key} = {_toml(value)} must be > 0")
    if hasattr(gains, "Gamma"):
        if not all(v >= 0 for v in gains.Gamma):
            raise ConfigError(f"{where}: Gamma = {_toml(gains.Gamma)} must be >= 0")
        for lo, hat, hi in zip(gains.theta_min, gains.theta_hat_0, gains.theta_max):
            if not lo <= hat <= hi:
                raise ConfigError(f"{where}: theta_hat_0 = {_toml(gains.theta_hat_0)} must lie within "
                                  f"theta_min = {_toml(gains.theta_min)} and theta_max = {_toml(gains.theta_max)}")


def read_gains_file(path: str | Path) -> dict:
    """The whole TOML document of a gains file; a ConfigError names the file."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the gains file: {exc}") from None


def load_gains(path: str | Path, controller: str, period: float | None = None):
    """The gains of `controller` from a gains file; a ConfigError names the file and the key.
    With `period` [s], the file's period_s must be that period (gains are designed for one)."""
    path = Path(path)
    data = read_gains_file(path)
    if data.get("version") != GAINS_VERSION:
        raise ConfigError(f"{path}: version = {data.get('version')!r}; this bench reads version {GAINS_VERSION}")
    if data.get("controller") != controller:
        raise ConfigError(f"{path}: controller = {data.get('controller')!r}, but the run's controller is {controller!r}")
    file_period = data.get("period_s")
    if "period_s" in data and (isinstance(file_period, bool) or not isinstance(file_period, (int, float))
                               or not 0 < file_period <= 0.01):
        raise ConfigError(f"{path}: period_s = {file_period!r} must be a period in (0, 0.01] s")
    if period is not None and file_period is not None and not math.isclose(file_period, period, rel_tol=1e-9):
        raise ConfigError(f"{path}: period_s = {file_period!r}, but the run's period is {period!r} s "
                          f"(gains are designed for one period: hil tune --period {period!r})")
    table = data.get("gains")
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: no [gains] table")
    return gains_from_table(str(path), controller, table)


def load_run_gains(cfg):
    """The gains a run configuration names (`cfg.gains`), or None for the paper's."""
    return load_gains(cfg.gains, cfg.controller, cfg.period) if cfg.gains else None


def _toml(value) -> str:
    """One TOML value: a number, a string, a boolean or a list of them."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        if isinstance(value, float) and not math.isfinite(value):
            return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def write_gains(path: str | Path, controller: str, period: float, gains, header: list[str] = (),
                design: dict | None = None, margins: list[dict] = ()) -> Path:
    """Write a gains file (version 1) that `load_gains(path, controller)` reads back as `gains`:
    every field of the dataclass; `header` as comment lines, `design` and `margins` as tables."""
    if not isinstance(gains, GAINS_CLASSES[controller]):
        raise ConfigError(f"gains of type {type(gains).__name__} do not fit {controller}")
    lines = [f"# {line}".rstrip() for line in header]
    lines += [f"version = {GAINS_VERSION}", f"controller = {_toml(controller)}", f"period_s = {_toml(float(period))}",
              "", "[gains]"]
    lines += [f"{f.name} = {_toml(getattr(gains, f.name))}" for f in dataclasses.fields(gains)]
    if design:
        lines += ["", "[design]"] + [f"{k} = {_toml(v)}" for k, v in design.items()]
    for row in margins:
        lines += ["", "[[margins]]"] + [f"{k} = {_toml(v)}" for k, v in row.items()]
    path = Path(path)
    if path.parent != Path(""):
        path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)
    return path

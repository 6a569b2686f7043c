"""Fault specifications: what to inject, when, and for how long. Grammar version 1.

On the command line, ``hil run --fault SPEC`` (repeatable)::

    SPEC  := KIND [":" FIELD ("," FIELD)*]
    FIELD := NAME "=" VALUE

    drop:frames=TPDO,at=1.0,burst=5          five TPDOs lost from t = 1.0 s on
    drop:frames=RPDO,at=0.5,for=1.0,p=0.05,seed=3
    delay:frames=TPDO,at=1.0,for=0.5,by=120us      (or by=50us..300us,seed=1: uniformly random)
    duplicate:frames=TPDO,at=1.0,for=0.2
    corrupt:frames=SYNC,at=1.0,burst=2       a frame that fails its CRC: lost, counted as a bus error
    busoff:at=1.0,for=20ms                   no frames at all
    babble:cob=0x001,load=0.3,at=1.0,for=0.5
    drive_fault:at=1.0[,node=1][,code=0x5530]
    encoder_glitch:at=1.0,axis=x,counts=400  |  encoder_freeze:at=1.0,for=50ms,axis=y
    torque_derate:at=1.0,factor=0.5[,for=...] |  torque_saturate:at=1.0,limit=2V[,for=...]
    drive_reset:at=1.0[,node=1]
    payload_step:at=1.0,kg=3
    friction:at=1.0,factor=1.5               |  cogging:at=1.0,factor=2
    disturbance:at=1.0,axis=y,step=0.3V      |  ...,impulse=1V,for=5ms  |  ...,sine=0.2V,hz=10[,for=...]
    stall:role=controller,at=1.0,for=50ms    (SIGSTOP, then SIGCONT; role controller or plant)
    kill:role=logger,at=1.0                  (role logger or hub)

``hil run --faults FILE.toml`` for a scenario: ``version = 1`` and one ``[[fault]]`` table per
fault with ``kind`` and the same fields (numbers as numbers, durations in seconds or as strings
with a unit). Times: ``at`` (s of run time, t = k Ts) or ``cycle`` (k); ``for`` (s) where the
fault lasts; ``seed`` where it is random (default: 1 + its place in the list, recorded). Units:
s, ms, us / µs for times; V for volts. Frame classes: SYNC, RPDO, TPDO, SDO, NMT, HEARTBEAT, EMCY,
or a COB-ID (``frames=0x181``).
"""
from __future__ import annotations

import re
import time
import tomllib
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from hil.errors import ConfigError

GRAMMAR_VERSION = 1
FRAME_CLASSES = ("SYNC", "RPDO", "TPDO", "SDO", "NMT", "HEARTBEAT", "EMCY")

# kind -> (category, required fields, optional fields)
KINDS: dict[str, tuple[str, tuple[str, ...], tuple[str, ...]]] = {
    "drop": ("bus", ("frames",), ("burst", "p", "for", "seed")),
    "delay": ("bus", ("frames", "by"), ("for", "burst", "seed")),
    "duplicate": ("bus", ("frames",), ("for", "burst")),
    "corrupt": ("bus", ("frames",), ("for", "burst", "p", "seed")),
    "busoff": ("bus", ("for",), ()),
    "babble": ("bus", ("cob", "load"), ("for",)),
    "drive_fault": ("drive", (), ("node", "code")),
    "encoder_glitch": ("drive", ("counts",), ("axis",)),
    "encoder_freeze": ("drive", ("for",), ("axis",)),
    "torque_derate": ("drive", ("factor",), ("for", "axis")),
    "torque_saturate": ("drive", ("limit",), ("for", "axis")),
    "drive_reset": ("drive", (), ("node",)),
    "payload_step": ("plant", ("kg",), ()),
    "friction": ("plant", ("factor",), ("for",)),
    "cogging": ("plant", ("factor",), ("for",)),
    "disturbance": ("plant", ("axis",), ("step", "impulse", "sine", "hz", "for")),
    "stall": ("process", ("role", "for"), ()),
    "kill": ("process", ("role",), ()),
}
_COMMON = ("at", "cycle")
_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6}
_TIME_FIELDS = ("at", "for", "by")
_VOLT_FIELDS = ("step", "impulse", "sine", "limit")


@dataclass(frozen=True)
class Fault:
    """One fault, validated; `params` holds the kind's own fields in SI units (s, V)."""

    kind: str
    at_s: float | None = None
    cycle: int | None = None
    duration_s: float | None = None
    seed: int = 1
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def category(self) -> str:
        return KINDS[self.kind][0]

    def start_cycle(self, period: float) -> int:
        if self.cycle is not None:
            return self.cycle
        return round((self.at_s or 0.0) / period)

    def end_cycle(self, period: float) -> int | None:
        """The first cycle no longer affected (None: for ever, or a burst counted in frames)."""
        if self.duration_s is None:
            return None
        return self.start_cycle(period) + max(1, round(self.duration_s / period))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Fault:
        return cls(**d)

    def describe(self) -> str:
        when = f"cycle {self.cycle}" if self.cycle is not None else f"t = {self.at_s:g} s"
        extra = ", ".join(_show(k, v) for k, v in self.params.items())
        span = f" for {self.duration_s:g} s" if self.duration_s is not None else ""
        return f"{self.kind} at {when}{span}" + (f" ({extra})" if extra else "")


def _show(name: str, value) -> str:
    if name == "by_s":
        lo, hi = (round(v * 1e6, 3) for v in value)
        return f"by={lo:g}us" if lo == hi else f"by={lo:g}us..{hi:g}us"
    if name.endswith("_V"):
        return f"{name[:-2]}={value:g}V"
    if name in ("cob", "code"):
        return f"{name}=0x{value:03X}"
    return f"{name}={value:g}" if isinstance(value, float) else f"{name}={value}"


def _number(where: str, name: str, value, units: dict[str, float] | None = None) -> float:
    if isinstance(value, bool):
        raise ConfigError(f"{where}: {name}={value!r} is not a number")
    if isinstance(value, (int, float)):
        return float(value)
    text = str(value).strip()
    m = re.fullmatch(r"([-+]?[0-9]*\.?[0-9]+(?:[eE][-+]?\d+)?)\s*([a-zA-Zµ]*)", text)
    if not m:
        raise ConfigError(f"{where}: {name}={value!r} is not a number")
    unit = m.group(2)
    if unit and (units is None or unit not in units):
        allowed = ", ".join(units) if units else "none"
        raise ConfigError(f"{where}: {name}={value!r}: unknown unit {unit!r} (allowed: {allowed})")
    return float(m.group(1)) * (units[unit] if unit else 1.0)


def _frames(where: str, value) -> str | int:
    text = str(value).strip()
    if text.upper() in FRAME_CLASSES:
        return text.upper()
    try:
        cob = int(text, 0)
    except ValueError:
        raise ConfigError(f"{where}: frames={value!r} is neither a frame class ({', '.join(FRAME_CLASSES)}) "
                          "nor a COB-ID") from None
    if not 0 <= cob <= 0x7FF:
        raise ConfigError(f"{where}: frames={value!r}: an 11-bit COB-ID is 0..0x7FF")
    return cob


def make_fault(kind: str, fields_: dict[str, Any], where: str, index: int = 0) -> Fault:
    """A Fault from a kind and its raw fields (strings from the CLI, or TOML values)."""
    if kind not in KINDS:
        close = [k for k in KINDS if k.startswith(kind[:3])] or list(KINDS)
        raise ConfigError(f"{where}: unknown fault kind {kind!r} (kinds: {', '.join(close)})")
    _category, required, optional = KINDS[kind]
    allowed = set(required) | set(optional) | set(_COMMON)
    unknown = sorted(set(fields_) - allowed)
    if unknown:
        raise ConfigError(f"{where}: {kind} has no field {unknown[0]!r} (fields: {', '.join(sorted(allowed))})")
    missing = [f for f in required if f not in fields_]
    if missing:
        raise ConfigError(f"{where}: {kind} needs {', '.join(missing)}")
    if ("at" in fields_) == ("cycle" in fields_):
        raise ConfigError(f"{where}: {kind} needs exactly one of at=SECONDS or cycle=N")
    at_s = cycle = duration = None
    if "at" in fields_:
        at_s = _number(where, "at", fields_["at"], _UNITS)
        if at_s < 0:
            raise ConfigError(f"{where}: at={fields_['at']!r} is before the run starts")
    else:
        cycle = int(_number(where, "cycle", fields_["cycle"]))
        if cycle < 0:
            raise ConfigError(f"{where}: cycle={fields_['cycle']!r} must be >= 0")
    if "for" in fields_:
        duration = _number(where, "for", fields_["for"], _UNITS)
        if duration <= 0:
            raise ConfigError(f"{where}: for={fields_['for']!r} must be positive")
    seed = int(_number(where, "seed", fields_["seed"])) if "seed" in fields_ else index + 1
    params: dict[str, Any] = {}
    for name, value in fields_.items():
        if name in _COMMON or name in ("for", "seed"):
            continue
        if name == "frames":
            params[name] = _frames(where, value)
        elif name == "by":
            text = str(value)
            if ".." in text:
                lo, hi = (_number(where, "by", v, _UNITS) for v in text.split("..", 1))
                if not 0 <= lo <= hi:
                    raise ConfigError(f"{where}: by={value!r}: the range must be 0 <= low <= high")
                params["by_s"] = (lo, hi)
            else:
                params["by_s"] = (_number(where, "by", value, _UNITS),) * 2
        elif name in ("role", "axis"):
            text = str(value).strip().lower()
            choices = {"role": ("controller", "plant") if kind == "stall" else ("logger", "hub"),
                       "axis": ("x", "y")}[name]
            if text not in choices:
                raise ConfigError(f"{where}: {name}={value!r} is not one of {', '.join(choices)}")
            params[name] = text
        elif name in ("cob", "code", "node", "burst", "counts"):
            v = _number(where, name, int(str(value), 0) if isinstance(value, str) and str(value).startswith("0x") else value)
            if v != int(v):
                raise ConfigError(f"{where}: {name}={value!r} must be a whole number")
            params[name] = int(v)
        elif name in _VOLT_FIELDS:
            params[name + "_V"] = _number(where, name, value, {"V": 1.0, "mV": 1e-3})
        else:  # p, load, factor, kg, hz
            params[name] = _number(where, name, value)
    _check_ranges(kind, params, where, duration)
    return Fault(kind, at_s, cycle, duration, seed, params)


def _check_ranges(kind: str, p: dict, where: str, duration) -> None:
    if "p" in p and not 0 < p["p"] <= 1:
        raise ConfigError(f"{where}: p={p['p']} must be in (0, 1]")
    if "burst" in p and p["burst"] < 1:
        raise ConfigError(f"{where}: burst={p['burst']} must be at least 1")
    if kind in ("drop", "corrupt", "delay", "duplicate") and duration is None and "burst" not in p:
        raise ConfigError(f"{where}: {kind} needs for=DURATION or burst=N")
    if "load" in p and not 0 < p["load"] <= 1:
        raise ConfigError(f"{where}: load={p['load']} is a share of the bus, in (0, 1]")
    if "factor" in p and p["factor"] < 0:
        raise ConfigError(f"{where}: factor={p['factor']} must be >= 0")
    if "kg" in p and not 0 <= p["kg"] <= 100:
        raise ConfigError(f"{where}: kg={p['kg']} is outside 0..100 kg")
    if "cob" in p and not 0 <= p["cob"] <= 0x7FF:
        raise ConfigError(f"{where}: cob={p['cob']:#x}: an 11-bit COB-ID is 0..0x7FF")
    if kind == "disturbance" and sum(k in p for k in ("step_V", "impulse_V", "sine_V")) != 1:
        raise ConfigError(f"{where}: disturbance needs one of step=, impulse= or sine=")
    if kind == "disturbance" and "sine_V" in p and "hz" not in p:
        raise ConfigError(f"{where}: a sine disturbance needs hz=")
    if kind == "disturbance" and "impulse_V" in p and duration is None:
        raise ConfigError(f"{where}: an impulse needs for=DURATION")


def parse_spec(text: str, index: int = 0) -> Fault:
    """One `--fault SPEC`; errors name the spec and the bad part."""
    where = f"--fault {text!r}"
    kind, _, rest = text.strip().partition(":")
    fields_: dict[str, str] = {}
    for part in filter(None, (p.strip() for p in rest.split(","))):
        name, sep, value = part.partition("=")
        if not sep or not name.strip():
            raise ConfigError(f"{where}: {part!r} is not NAME=VALUE")
        if name.strip() in fields_:
            raise ConfigError(f"{where}: {name.strip()!r} is given twice")
        fields_[name.strip()] = value.strip()
    return make_fault(kind.strip(), fields_, where, index)


def load_scenario(path: str | Path, start_index: int = 0) -> list[Fault]:
    """The faults of a scenario file (TOML, version 1)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the fault scenario: {exc}") from None
    if data.get("version") != GRAMMAR_VERSION:
        raise ConfigError(f"{path}: version = {data.get('version')!r}; this bench reads version {GRAMMAR_VERSION}")
    unknown = sorted(set(data) - {"version", "fault"})
    if unknown:
        raise ConfigError(f"{path}: unknown key {unknown[0]!r} (keys: version, fault)")
    faults = []
    for i, table in enumerate(data.get("fault", [])):
        if not isinstance(table, dict) or "kind" not in table:
            raise ConfigError(f"{path}: fault {i + 1} needs a kind")
        table = dict(table)
        kind = str(table.pop("kind"))
        faults.append(make_fault(kind, table, f"{path}: fault {i + 1} ({kind})", start_index + i))
    if not faults:
        raise ConfigError(f"{path}: the scenario has no [[fault]]")
    return faults


# -- what the roles saw, and the record of a run's faults ------------------------------------

class Detections:
    """What a role noticed, as it can see it (frames, statuswords, heartbeats), never from the
    injector's knowledge: the first cycle of each episode of each kind (the first `per_kind` and
    the latest `per_kind` of them, so an hours-long run stays small), and how often each kind
    happened."""

    def __init__(self, by: str, per_kind: int = 20, on_event=None):
        self.by, self.per_kind = by, per_kind
        self.on_event = on_event  # on_event(**record): each new record, as a telemetry event
        self.first: dict[str, list[dict]] = {}
        self.latest: dict[str, deque] = {}
        self.counts: dict[str, int] = {}
        self._open: set[str] = set()

    def saw(self, what: str, cycle: int, episode: bool = True, **info) -> bool:
        """`what` happened in `cycle`. With `episode`, only its first cycle is recorded until
        `cleared(what)`. Returns True when this is a new record (to log or publish it once)."""
        self.counts[what] = self.counts.get(what, 0) + 1
        if episode and what in self._open:
            return False
        if episode:
            self._open.add(what)
        record = {"by": self.by, "what": what, "cycle": int(cycle), "t_wall": time.time(), **info}
        first = self.first.setdefault(what, [])
        if len(first) < self.per_kind:
            first.append(record)
        else:
            self.latest.setdefault(what, deque(maxlen=self.per_kind)).append(record)
        if self.on_event is not None and self.counts[what] <= 10 * self.per_kind:
            self.on_event(**record)
        return True

    def cleared(self, what: str) -> None:
        self._open.discard(what)

    def to_list(self) -> list[dict]:
        events = [e for v in self.first.values() for e in v] + [e for v in self.latest.values() for e in v]
        return sorted((dict(e) for e in events), key=lambda e: (e["cycle"], e["t_wall"]))


# what each kind of fault shows, to the role that can see it (the first such detection at or
# after the injection counts as the fault's detection)
SHOWS_AS: dict[str, tuple[str, ...]] = {
    "drop": ("tpdo_missing", "tpdo_lost", "rpdo_missing", "sync_missed", "heartbeat_lost", "sdo_timeout"),
    "delay": ("tpdo_missing", "tpdo_lost", "tpdo_stale", "rpdo_missing", "sync_missed"),
    "duplicate": ("tpdo_stale", "rpdo_duplicate", "sync_repeated"),
    "corrupt": ("tpdo_missing", "tpdo_lost", "rpdo_missing", "sync_missed", "heartbeat_lost"),
    "busoff": ("tpdo_missing", "tpdo_lost", "rpdo_missing", "sync_missed", "heartbeat_lost"),
    "babble": ("unexpected_frames",),
    "drive_fault": ("drive_fault", "emcy"),
    "encoder_glitch": ("envelope",),
    "encoder_freeze": ("envelope",),
    "torque_derate": ("envelope",),
    "torque_saturate": ("envelope",),
    "drive_reset": ("drive_reset",),
    "payload_step": ("envelope",),
    "friction": ("envelope",),
    "cogging": ("envelope",),
    "disturbance": ("envelope",),
    "stall": ("tpdo_missing", "tpdo_lost", "heartbeat_lost", "rpdo_missing", "sync_missed", "drive_fault", "emcy"),
    "kill": ("telemetry_lost",),
}


def _latency(d: dict, cycle: int, t_wall: float | None, period: float, realtime: bool) -> float | None:
    """Seconds from the injection to detection d: on the wall clock in realtime and where the
    detector counts no cycles (the supervisor), else in cycles (lockstep: virtual time)."""
    if d.get("cycle") is not None and not (realtime and t_wall is not None):
        return (d["cycle"] - cycle) * period if d["cycle"] >= cycle else None
    return None if t_wall is None else d["t_wall"] - t_wall


def summarize(faults: list[Fault], injected: list[dict], detections: list[dict], period: float,
              outcome: str, stop: dict | None, disabled: dict | None, drive_states: list[str],
              bus_errors: int = 0, telemetry_lost: str | None = None, realtime: bool = False) -> dict:
    """The `faults` section of indexes.json.

    `injected`: {"fault": index, "cycle", "frames"?, "by"} from whoever injected (a role's bus
    layer, the drive simulator, the injector process); `detections`: the roles' Detections;
    `stop`: the controller's stop ({"cycle", "reason"}) or None; `disabled`: the plant's first
    cycle with an axis no longer in OPERATION ENABLED after the injection ({"cycle", "t_wall"}) or
    None. The reaction latency is counted in cycles in lockstep (virtual time), on the wall clock
    in realtime and for process faults (a stalled drive reacts only once it runs again); so is
    the detection latency."""
    rows = []
    # the reaction belongs to the fault that caused the stop: the last one injected before it
    started = {i: min(e["cycle"] for e in injected if e.get("fault") == i and e.get("cycle") is not None)
               for i in {e.get("fault") for e in injected if e.get("cycle") is not None}}
    limit = stop["cycle"] if stop and stop.get("cycle") is not None else float("inf")
    before = [(c, i) for i, c in started.items() if c <= limit]
    cause = max(before)[1] if before else None
    for i, f in enumerate(faults):
        mine = [e for e in injected if e.get("fault") == i]
        cycle = min((e["cycle"] for e in mine if e.get("cycle") is not None), default=None)
        t_wall = min((e["t_wall"] for e in mine if e.get("t_wall") is not None), default=None)
        frames = sum(e.get("frames", 0) for e in mine) if any("frames" in e for e in mine) else None
        seen, latency = None, None
        wall = realtime or f.category == "process"  # a stall or a kill lasts wall-clock time
        if cycle is not None:
            found = [(lat, d) for d in detections if d["what"] in SHOWS_AS.get(f.kind, ())
                     for lat in [_latency(d, cycle, t_wall, period, wall)] if lat is not None and lat >= 0]
            if found:
                latency, seen = min(found, key=lambda x: x[0])
        row = {"index": i, "kind": f.kind, "spec": f.describe(), "seed": f.seed, "injected": cycle is not None,
               "cycle": cycle, "t": None if cycle is None else cycle * period, "frames": frames,
               "detected": seen is not None, "detected_by": seen and seen["by"], "detected_as": seen and seen["what"],
               "detected_cycle": seen and seen.get("cycle"), "detection_latency_s": latency,
               "reaction_latency_s": None}
        signalled = [e["signalled_cycle"] for e in mine if e.get("signalled_cycle") is not None]
        if signalled:  # a stall or a kill: the cycle its signal went out in
            row["signalled_cycle"] = min(signalled)
        resumed = [e["resumed_cycle"] for e in mine if e.get("resumed_cycle") is not None]
        if resumed:  # a stall: the cycle of its SIGCONT
            row["resumed_cycle"] = max(resumed)
            row["role"] = f.params.get("role")
        if cycle is not None and outcome in ("fault", "envelope") and disabled is not None and i == cause:
            if wall and t_wall is not None:
                row["reaction_latency_s"] = max(0.0, disabled["t_wall"] - t_wall)
            elif disabled["cycle"] >= cycle:
                row["reaction_latency_s"] = (disabled["cycle"] - cycle) * period
        rows.append(row)
    return {"grammar": GRAMMAR_VERSION, "outcome": outcome, "faults": rows, "detections": detections,
            "stop": stop, "drives_disabled_at": disabled, "drives_end": drive_states,
            "drives_disabled": bool(drive_states) and all(s != "OPERATION_ENABLED" for s in drive_states),
            "bus_errors": bus_errors, "telemetry_lost": telemetry_lost}


def fault_list(specs: list[str] | None = None, scenario: str | Path | None = None) -> list[Fault]:
    """The faults of `--fault SPEC ...` and `--faults FILE`, in that order (seeds by place)."""
    faults = [parse_spec(s, i) for i, s in enumerate(specs or [])]
    if scenario:
        faults += load_scenario(scenario, start_index=len(faults))
    return faults


def _ms(seconds: float | None) -> str:
    return "—" if seconds is None else f"{seconds * 1e3:.1f} ms"


def format_fault_record(record: dict) -> str:
    """indexes.json's `faults` section as a few lines for the terminal."""
    lines = [f"faults: outcome {record['outcome']}; drives at the end: {', '.join(record['drives_end']) or '?'} "
             f"({'disabled' if record['drives_disabled'] else 'NOT disabled'})"]
    for row in record["faults"]:
        if not row["injected"]:
            lines.append(f"  {row['spec']}: not injected" + (f" ({row['error']})" if row.get("error") else
                                                             " (the run ended before it)"))
            continue
        frames = f", {row['frames']} frames" if row["frames"] is not None else ""
        seen = (f"detected by the {row['detected_by']} as {row['detected_as']} after {_ms(row['detection_latency_s'])}"
                if row["detected"] else "not detected")
        react = f"; drives disabled after {_ms(row['reaction_latency_s'])}" if row["reaction_latency_s"] is not None else ""
        if row.get("in_step_after_periods") is not None:
            since = ("the plant woke (its FMU integrated the gap in "
                     f"{_ms(row['plant_catch_up_s'])})" if row.get("plant_catch_up_s") else "SIGCONT")
            react += f"; back in step {row['in_step_after_periods']} periods after {since}"
        lines.append(f"  {row['spec']} (cycle {row['cycle']}{frames}): {seen}{react}")
    if record.get("stop"):
        lines.append(f"  the controller quick-stopped every axis at cycle {record['stop']['cycle']}: "
                     f"{record['stop']['reason']}")
    if record.get("bus_errors"):
        lines.append(f"  bus errors (frames that failed their CRC): {record['bus_errors']}")
    if record.get("telemetry_lost"):
        lines.append(f"  telemetry lost: {record['telemetry_lost']}")
    return "\n".join(lines)

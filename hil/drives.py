"""Drive descriptions: what the master must know about each axis's drive, and the units chain.

The law computes volts (the paper's plant input u, with its ±10 V saturation). A CiA 402 drive in
cyclic synchronous torque mode takes target torque 0x6071 as an INTEGER16 in per-thousand (‰) of
its rated torque 0x6076 (UNSIGNED32 in mNm; for a linear motor, rated force in mN), limited by max
torque 0x6072 (‰). Its position actual 0x6064 is in position units set by its factor group
(0x608F encoder resolution, 0x6091 gear ratio, 0x6092 feed constant). The chain, per axis:

    u [V] --force_constant [N/V]--> F [N] --1000 / rated force [N]--> 0x6071 [‰], rounded,
          clamped to ±0x6072 and to the INTEGER16 range
    0x6064 [position units] --position_unit_m--> q [m]

Worked number, the `drive-1ms` preset (force constant 100 N/V, rated force 250 N, max 3000 ‰):
u = 1.234 V -> F = 123.4 N -> 1000 · 123.4 / 250 = 493.6 ‰ -> 0x6071 = 494; the drive applies
494 · 250 N / 1000 = 123.5 N, the law's 1.235 V: one step of 0.25 N (2.5 mV) of quantisation.
A position actual of 12 345 units of 1 µm is q = 12.345 mm.

The bench's simulated drive (plant_fmu) uses the same chain in the other direction, with its own
description: the master and the drive agree only if their descriptions do, which the master
checks at boot (`check_drive`).

A description is a preset by name (PRESETS) or a TOML file (version 1), see `load_description`.
"""
from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Annotated, Any, Literal

from hil.errors import ConfigError
from hil.jit import jitable
from hil.schema import bad_value_message, check, spec, unknown_field_message

DESCRIPTION_VERSION = 1
U_MAX_V = 10.0  # the law's saturation (paper: ±10 V)
INT16_MAX = 32767
CIA402_SERVO_DEVICE_TYPE = 0x00020192  # 0x1000: CiA 402 (0x0192), servo drive (0x0002)
CST_MODE = 10  # 0x6060: cyclic synchronous torque; 0x6502 bit 9 says the drive supports it
CST_SUPPORTED_BIT = 1 << (CST_MODE - 1)
MANUFACTURER_AREA = (0x2000, 0x5FFF)  # CiA 301's manufacturer-specific profile area of the dictionary
# the objects the master uses where a drive has them (docs/drives.md): a simulated drive may lack
# each; "0xIIII" is the whole object, "0xIIII:SS" one sub-index
OPTIONAL_OBJECTS = ("0x1019", "0x60C2", "0x1016", "0x1016:01", "0x1400:05", "0x6502")


@jitable
def volts_to_code(u: float, code_per_volt: float, max_code: int) -> int:
    """The law's volts -> 0x6071 [‰]: saturate at ±10 V, round half to even, clamp to ±max_code."""
    u = min(U_MAX_V, max(-U_MAX_V, u))
    c = round(u * code_per_volt)
    return min(max_code, max(-max_code, c))


@dataclass(frozen=True)
class FactorGroup:
    """CiA 402 factor group: one position unit is feed / (increments · gear) of the encoder's
    motion. Kept as the drive's raw values, to check them against the drive at boot."""

    encoder_increments: Annotated[int, spec(desc="0x608F:1", gt=0)] = 1
    motor_revolutions: Annotated[int, spec(desc="0x608F:2", gt=0)] = 1
    gear_motor_revolutions: Annotated[int, spec(desc="0x6091:1", gt=0)] = 1
    gear_shaft_revolutions: Annotated[int, spec(desc="0x6091:2", gt=0)] = 1
    feed: Annotated[int, spec(desc="0x6092:1", gt=0)] = 1
    feed_shaft_revolutions: Annotated[int, spec(desc="0x6092:2", gt=0)] = 1

    def objects(self) -> dict[tuple[int, int], int]:
        return {(0x608F, 1): self.encoder_increments, (0x608F, 2): self.motor_revolutions,
                (0x6091, 1): self.gear_motor_revolutions, (0x6091, 2): self.gear_shaft_revolutions,
                (0x6092, 1): self.feed, (0x6092, 2): self.feed_shaft_revolutions}


@dataclass(frozen=True)
class AxisDrive:
    """One axis's drive: the units chain and what to check and set at boot."""

    # finite numbers: TOML has inf and nan
    force_constant_N_per_V: Annotated[float, spec("N/V", "the paper's plant input gain (the FMU's force_constant)",
                                                       gt=0, allow_inf_nan=False)] = 100.0
    rated_force_N: Annotated[float, spec("N", "0x6076 (mN on the wire)", gt=0, allow_inf_nan=False)] = (
        1e6 / INT16_MAX)  # the bench preset: ±32767 = ±10 V
    max_torque_permille: Annotated[int, spec("‰", "0x6072", ge=1, le=INT16_MAX)] = INT16_MAX
    torque_offset_permille: Annotated[int, spec("‰", "0x60B2, added by the drive in CST")] = 0
    position_unit_m: Annotated[float, spec("m", "one unit of 0x6064", gt=0, allow_inf_nan=False)] = 0.5e-6
    factor_group: FactorGroup | None = None
    min_cycle_s: Annotated[float, spec("s", "the drive's shortest SYNC period (0x1006)", ge=0,
                                            allow_inf_nan=False)] = 0.0
    # the drive's own protections, set at boot where it has them
    rpdo_deadline_cycles: Annotated[int, spec(desc="0x1400:05 event timer as a deadline, in periods (0: off)",
                                                   ge=0)] = 0
    sync_window_fraction: Annotated[float, spec(desc="0x1007 as a share of the period (0: off)", ge=0, le=1)] = 0.0
    abort_option: Annotated[int, spec(desc="0x6007 on a communication error: 0 none, 1 fault (the EDS default), "
                                                "2 disable voltage, 3 quick stop", ge=0, le=3)] = 1
    # the index of a manufacturer-specific U8 object that echoes the counter of the SYNC a TPDO
    # answers, mappable into that TPDO (0: the drive has none). The bench's simulator has one at
    # 0x2100; a real drive's manufacturer area (0x2000..0x5FFF, CiA 301) means what its vendor
    # says, so the master maps an echo only where the description names it, never by presence.
    sync_counter_echo: Annotated[int, spec(desc="the SYNC counter echo's index (0: none)", ge=0)] = 0x2100
    # what the bench's simulator is, as this drive (the master reads neither: it finds out by SDO)
    transitions: Annotated[Literal["at_sync", "on_arrival"],
                           spec(desc="a controlword in a synchronous RPDO takes effect at the next SYNC, the "
                                     "last one winning (CiA 301), or on arrival (a lenient simulator)")] = "at_sync"
    absent_objects: Annotated[tuple[str, ...], spec(desc="optional objects the simulated drive does not have: "
                                                         + ", ".join(OPTIONAL_OBJECTS))] = ()

    def absent(self) -> frozenset[tuple[int, int | None]]:
        """`absent_objects` as (index, sub-index), sub-index None for a whole object."""
        return frozenset((int(o[:6], 16), int(o[7:], 16) if len(o) > 6 else None) for o in self.absent_objects)

    @property
    def code_per_volt(self) -> float:
        return 1000.0 * self.force_constant_N_per_V / self.rated_force_N

    @property
    def max_code(self) -> int:
        return min(INT16_MAX, self.max_torque_permille)

    def volts_to_code(self, u: float) -> int:
        """The law's volts -> 0x6071 [‰]: saturate at ±10 V, round, clamp to ±0x6072."""
        u = float(u)
        if u != u:  # NaN: command nothing rather than something arbitrary
            raise ValueError("target voltage is NaN")
        return int(volts_to_code(u, self.code_per_volt, self.max_code))

    def code_to_volts(self, c: int) -> float:
        """0x6071 [‰] -> the law's volts (what the drive applies, in the law's unit)."""
        return int(c) / self.code_per_volt

    def code_to_force(self, c: int) -> float:
        """0x6071 [‰] (+ 0x60B2) -> force [N], as the drive applies it."""
        return (int(c) + self.torque_offset_permille) * self.rated_force_N / 1000.0

    @property
    def rated_force_mN(self) -> int:
        return round(self.rated_force_N * 1000.0)

    def objects(self) -> dict[tuple[int, int], int]:
        """The objects (index, sub) the master reads at boot and compares (per axis, before the
        +0x800 offset of a two-axis node)."""
        out = {(0x6076, 0): self.rated_force_mN, (0x6072, 0): self.max_torque_permille,
               (0x60B2, 0): self.torque_offset_permille}
        if self.factor_group is not None:
            out.update(self.factor_group.objects())
        return out


@dataclass(frozen=True)
class DriveDescription:
    """The drives of a gantry: one AxisDrive per axis (x, y), where each axis's node sits (its
    node ID and, with one bus per axis, its CAN channel), and the master's limits."""

    name: str = "bench"
    x: AxisDrive = field(default_factory=AxisDrive)
    y: AxisDrive = field(default_factory=AxisDrive)
    nodes: Annotated[tuple[Annotated[int, spec(ge=1, le=127)], ...] | None,
                     spec(desc="CANopen node IDs; None: the profile's")] = None
    channels: Annotated[tuple[Annotated[str, spec(min_length=1)], ...] | None,
                        spec(desc="one bus per axis: the x and y channels", min_length=2, max_length=2)] = None
    envelope: Annotated[dict[str, Any], spec(desc="EnvelopeLimits' fields")] = field(default_factory=dict)
    what: str = ""

    @property
    def axes(self) -> tuple[AxisDrive, AxisDrive]:
        return (self.x, self.y)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DriveDescription:
        d = dict(d)
        for axis in ("x", "y"):
            a = dict(d.get(axis) or {})
            if a.get("factor_group") is not None:
                a["factor_group"] = FactorGroup(**a["factor_group"])
            d[axis] = AxisDrive(**a)
        for key in ("nodes", "channels"):
            if d.get(key) is not None:
                d[key] = tuple(d[key])
        return cls(**d)


def _linear(force_N: float, max_permille: int, unit_m: float, min_cycle_s: float) -> AxisDrive:
    # a linear motor with a linear scale: one increment per unit, feed 1 unit
    return AxisDrive(rated_force_N=force_N, max_torque_permille=max_permille, position_unit_m=unit_m,
                     factor_group=FactorGroup(), min_cycle_s=min_cycle_s, rpdo_deadline_cycles=3,
                     sync_window_fraction=0.5, abort_option=3,  # 3: quick stop, brake before disabling
                     sync_counter_echo=0)  # a real drive: no SYNC counter echo, TPDOs matched by arrival


PRESETS: dict[str, DriveDescription] = {
    "bench": DriveDescription(
        "bench", what="the bench's own scale: ±32767 = ±10 V, 0.5 µm counts, 0.2 ms; not a real drive"),
    # Modelled on public manuals (docs/drives.md, "What real drives do in CST"): SYNC periods in 1 ms
    # multiples (Kollmorgen AKD class), rated force of a mid-size linear motor, max torque 300 %.
    "drive-1ms": DriveDescription(
        "drive-1ms", x=_linear(250.0, 3000, 1e-6, 1e-3), y=_linear(250.0, 3000, 1e-6, 1e-3),
        what="a 1 ms-minimum CiA 402 drive: 0x6071 in ‰ of 250 N rated force, max 3000 ‰, 1 µm position "
             "units, RPDO deadline 3 periods, synchronous window half a period, 0x6007 = quick stop, "
             "no SYNC counter echo"),
    # A faster class (AKD2G: down to 250 µs), a finer scale.
    "drive-250us": DriveDescription(
        "drive-250us", x=_linear(400.0, 2500, 0.1e-6, 250e-6), y=_linear(400.0, 2500, 0.1e-6, 250e-6),
        what="a 250 µs CiA 402 drive: ‰ of 400 N rated force, max 2500 ‰, 0.1 µm position units"),
}


FMU_FORCE_CONSTANT = 100.0  # N/V: the gantry FMU's default force_constant parameter


def drive_to_fmu_volts(axis: AxisDrive, fmu_force_constant: float = FMU_FORCE_CONSTANT):
    """The simulated drive's power stage: 0x6071 [‰] (+ 0x60B2) -> force -> the FMU's input volts.
    One multiply per cycle (the hot path)."""
    scale = axis.rated_force_N / 1000.0 / fmu_force_constant
    offset = axis.torque_offset_permille

    def to_volts(code: int) -> float:
        return (code + offset) * scale

    return to_volts


def load_description(spec: str | Path | dict | None) -> DriveDescription:
    """A preset by name, a TOML file, or its parsed table. A file::

        version = 1
        preset = "drive-1ms"          # optional: start from a preset
        nodes = [1, 2]                # optional
        channels = ["can0", "can1"]   # optional: one bus per axis
        [x]                           # AxisDrive's fields, e.g.
        rated_force_N = 250.0
        position_unit_m = 1e-6
        [x.factor_group]
        encoder_increments = 1
        [y]
        ...
        [envelope]                    # EnvelopeLimits' fields
        following_error_m = 0.005
    """
    if spec is None:
        return PRESETS["bench"]
    if isinstance(spec, str) and spec in PRESETS:
        return PRESETS[spec]
    if isinstance(spec, dict):
        return _from_table("drive description", spec)
    path = Path(spec)
    if not path.exists():
        raise ConfigError(f"drive description {str(spec)!r}: neither a preset ({', '.join(PRESETS)}) nor a file")
    try:
        table = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the drive description: {exc}") from None
    return _from_table(str(path), table)


def _from_table(where: str, table: dict) -> DriveDescription:
    """The description a table says: its preset (default: bench) with the fields it gives. version
    and preset are the file's, not DriveDescription's fields, so they are checked here."""
    table, keys = dict(table), ["version", "preset"] + [f.name for f in fields(DriveDescription)]
    version, preset = table.pop("version", None), table.pop("preset", "bench")
    if version != DESCRIPTION_VERSION:
        wrong = bad_value_message(version, f"should be {DESCRIPTION_VERSION}")
        raise ConfigError(f"{where}: version: {'missing (the file must say it)' if version is None else wrong}")
    if unknown := [k for k in table if k not in keys]:
        raise ConfigError(f"{where}: " + "; ".join(f"{k}: {unknown_field_message(k, keys)}" for k in unknown))
    if not isinstance(preset, str) or preset not in PRESETS:
        expected = f"should be one of {', '.join(PRESETS)}"
        raise ConfigError(f"{where}: preset: {bad_value_message(preset, expected)}")
    base = PRESETS[preset]
    axes = {a: replace(getattr(base, a), **check(AxisDrive, table.pop(a, {}), where=where, section=f"[{a}]"))
            for a in ("x", "y")}
    for a, drive in axes.items():
        given, absent = drive.absent_objects, tuple(o.upper().replace("X", "x") for o in drive.absent_objects)
        if unknown := [o for o, n in zip(given, absent) if n not in OPTIONAL_OBJECTS]:
            raise ConfigError(f"{where}: [{a}].absent_objects: {bad_value_message(unknown[0], 'should be one of ' + ', '.join(OPTIONAL_OBJECTS))}")
        axes[a] = drive = replace(drive, absent_objects=absent)
        if drive.sync_counter_echo and not MANUFACTURER_AREA[0] <= drive.sync_counter_echo <= MANUFACTURER_AREA[1]:
            raise ConfigError(f"{where}: [{a}].sync_counter_echo: 0x{drive.sync_counter_echo:X}: should be 0 (none) "
                              "or an index of the manufacturer-specific area 0x2000..0x5FFF (CiA 301)")
    given = check(DriveDescription, table, where=where, section="")
    from hil.config import EnvelopeLimits  # hil.config imports this module (its presets)

    check(EnvelopeLimits, given.get("envelope", {}), where=where, section="[envelope]")
    name = Path(where).stem if where.endswith(".toml") else preset
    return DriveDescription(**{"name": name, "what": base.what, **given, **axes, "nodes": given.get("nodes") or None})


def mismatches(axis_name: str, want: AxisDrive, read: dict[tuple[int, int], int]) -> list[str]:
    """What the drive's own objects say differently from the description: one line each, naming
    the object and both values."""
    out = []
    for (index, sub), value in want.objects().items():
        got = read.get((index, sub))
        if got is not None and got != value:
            out.append(f"axis {axis_name}: 0x{index:04X}:{sub:02X} is {got} on the drive, {value} in the description")
    return out

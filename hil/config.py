"""One configuration object for a run. The CLI builds it; every role receives it (as JSON)."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from typing import Any

CONTROLLERS = ("pid", "arc", "dcarc")
CONTOUR_NAMES = ("circle", "ellipse")
SETS = (1, 2, 3)

PAYLOAD_SET2_KG = 5.2
# Set 3: "a simulated 0.6-V electrical signal is added to the input of Y-axis at t = 1.86 s and
# removed at t = 4.86 s" (Section VI.C).
SET3_DISTURBANCE_V = 0.6
SET3_ON_S, SET3_OFF_S = 1.86, 4.86

ENCODER_RESOLUTION_M = 0.5e-6


class ConfigError(ValueError):
    """A bad configuration value; the message names the field."""


@dataclass(frozen=True)
class ExperimentSet:
    number: int
    payload_kg: float
    d_y_V: float
    d_on_s: float
    d_off_s: float

    def disturbance(self, t: float) -> tuple[float, float]:
        """(d_x, d_y) [V] at time t."""
        if self.d_y_V and self.d_on_s <= t < self.d_off_s:
            return 0.0, self.d_y_V
        return 0.0, 0.0


def experiment_set(number: int) -> ExperimentSet:
    if number == 1:
        return ExperimentSet(1, 0.0, 0.0, 0.0, 0.0)
    if number == 2:
        return ExperimentSet(2, PAYLOAD_SET2_KG, 0.0, 0.0, 0.0)
    if number == 3:
        return ExperimentSet(3, 0.0, SET3_DISTURBANCE_V, SET3_ON_S, SET3_OFF_S)
    raise ConfigError(f"set: unknown test set {number!r}; choose 1, 2 or 3")


@dataclass
class RunConfig:
    controller: str = "dcarc"
    contour: str = "circle"
    set: int = 1
    duration: float = 6.5
    period: float = 0.0002
    mode: str = "lockstep"
    profile: str = "fd"
    fmu: str | None = None  # path to a user FMU; None builds ours
    fmi_version: int = 2
    plant_parameters: dict[str, float] = field(default_factory=dict)
    out: str | None = None
    # Bandwidth scale of the paper's gains (controller_rt.laws.gains.rescaled); the paper's gains
    # are for Ts = 0.2 ms, `--rescale-gains` sets 0.2 ms / period.
    gain_scale: float = 1.0
    # The bus (see hil.bus.BusConfig): interface, channel, fd, and the physical bitrates the
    # schedule is checked against.
    bus: dict[str, Any] = field(default_factory=dict)
    node_ids: list[int] | None = None  # classical: one per axis (default 1, 2); fd: one (default 1)
    allow_overload: bool = False  # run a schedule that would not fit the configured physical bus
    heartbeat_ms: int = 100
    consumer_timeout_ms: int = 1000
    boot_timeout: float = 10.0
    run_id: str | None = None
    # The Zenoh hub `hil run` hosts in its logger (None: no telemetry), and the endpoints the
    # roles connect to (set by `hil run`); see hil.telemetry. Loopback only.
    telemetry_hub: str | None = "tcp/127.0.0.1:7447"
    telemetry_connect: list[str] | None = None
    # Receivers poll for this long before they block (µs). Waking a blocked process costs 35-50 µs
    # here; polling wins only where a core is free for each spinning process.
    poll_us: int = 0
    rt_priority: int | None = None  # SCHED_FIFO priority of the controller (plant: one less)
    clock: str = "deadline"  # "naive": time.sleep(Ts) with no deadline arithmetic, to show it fails
    pipeline: bool = False  # realtime: the law uses the TPDO of the previous SYNC (two periods of delay)
    controller_cpu: int | None = None
    plant_cpu: int | None = None

    def validate(self) -> "RunConfig":
        if self.controller not in CONTROLLERS:
            raise ConfigError(f"controller: {self.controller!r} is not one of {', '.join(CONTROLLERS)}")
        if self.contour not in CONTOUR_NAMES:
            raise ConfigError(f"contour: {self.contour!r} is not one of {', '.join(CONTOUR_NAMES)}")
        experiment_set(self.set)
        if not (self.period > 0 and self.period <= 0.01):
            raise ConfigError(f"period: {self.period!r} s is outside (0, 0.01] s")
        if not self.duration > 0:
            raise ConfigError(f"duration: {self.duration!r} s must be positive")
        if self.fmi_version not in (2, 3):
            raise ConfigError(f"fmi_version: {self.fmi_version!r} must be 2 or 3")
        if self.mode not in ("lockstep", "realtime"):
            raise ConfigError(f"mode: {self.mode!r} must be lockstep or realtime")
        if self.profile not in ("classical", "fd"):
            raise ConfigError(f"profile: {self.profile!r} must be classical or fd")
        return self

    @property
    def cycles(self) -> int:
        return int(round(self.duration / self.period))

    @property
    def experiment_set(self) -> ExperimentSet:
        return experiment_set(self.set)

    def plant_parameter_values(self) -> dict[str, float]:
        """FMU parameters for this run: the set's payload, then the user's overrides."""
        params = {"payload_kg": self.experiment_set.payload_kg}
        params.update(self.plant_parameters)
        return params

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "RunConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown configuration field(s): {', '.join(unknown)}")
        return cls(**data).validate()

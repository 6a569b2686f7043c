"""One configuration object for a run. The CLI builds it; every role receives it (as JSON)."""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field

from hil.drives import PRESETS, DriveDescription, load_description
from hil.errors import BusError, ConfigError
from hil.schema import SECTIONS, adapter, check
from hil.schema import spec as _f

CONTROLLERS = ("pid", "arc", "dcarc")
LAW_ENTRY_POINTS = "hil.laws"  # the group under which a package registers a law of its own


def is_law_file(name: str) -> bool:
    """Whether a controller name is a law in a Python file (path/to/law.py, path/to/law.py:NAME)."""
    return name.partition(":")[0].endswith(".py")


def law_names() -> list[str]:
    """The names a controller can be: the paper's laws and those registered by entry point."""
    import importlib.metadata

    registered = {ep.name for ep in importlib.metadata.entry_points(group=LAW_ENTRY_POINTS)}
    return list(CONTROLLERS) + sorted(registered - set(CONTROLLERS))


def check_law_name(name: str) -> None:
    """ConfigError unless `name` is a known law or an existing law file."""
    if is_law_file(name):
        path = Path(name.partition(":")[0])
        if not path.is_file():
            raise ConfigError(f"controller {name!r}: no such file {path}")
    elif name not in CONTROLLERS and name not in law_names():
        raise ConfigError(f"unknown controller {name!r}; choose one of {', '.join(law_names())}, "
                          "or a file path/to/law.py[:NAME] that defines a Law")
CONTOUR_NAMES = ("circle", "ellipse")
SETS = (1, 2, 3)

PAYLOAD_SET2_KG = 5.2
# Set 3: "a simulated 0.6-V electrical signal is added to the input of Y-axis at t = 1.86 s and
# removed at t = 4.86 s" (Section VI.C).
SET3_DISTURBANCE_V = 0.6
SET3_ON_S, SET3_OFF_S = 1.86, 4.86

PAPER_PERIOD_S = 0.0002   # Ts of the paper's experiments, the period its gains are tuned for
ENCODER_RESOLUTION_M = 0.5e-6
SETTLED_FROM_S = 0.5      # every contour starts at rest while the reference moves: `settled` skips that

BUS_INTERFACES = ("socketcan", "hostbus", "udp_multicast", "virtual")
UDP_GROUP = "239.74.163.2"  # python-can's default IPv4 group, kept inside the namespace


@dataclass(frozen=True)
class ExperimentSet:
    number: int
    payload_kg: float
    d_y_V: float
    d_on_s: float
    d_off_s: float

    def cycles(self, period: float) -> tuple[int, int]:
        """(the first cycle of the disturbance, the first cycle after it)."""
        return _first_cycle(self.d_on_s, period), _first_cycle(self.d_off_s, period)

    def disturbance(self, k: int, period: float) -> tuple[float, float]:
        """(d_x, d_y) [V] applied from SYNC k on. Switched on the cycle index, so that every role
        (reference, plant, lockstep or realtime) switches in the same cycle: on from the first k
        with k Ts >= d_on_s, off from the first k with k Ts >= d_off_s."""
        if self.d_y_V and _first_cycle(self.d_on_s, period) <= k < _first_cycle(self.d_off_s, period):
            return 0.0, self.d_y_V
        return 0.0, 0.0


def _first_cycle(t: float, period: float) -> int:
    """The first cycle index k with k * period >= t (to within 1e-9 of a period)."""
    return math.ceil(t / period - 1e-9)


def experiment_set(number: int) -> ExperimentSet:
    if number == 1:
        return ExperimentSet(1, 0.0, 0.0, 0.0, 0.0)
    if number == 2:
        return ExperimentSet(2, PAYLOAD_SET2_KG, 0.0, 0.0, 0.0)
    if number == 3:
        return ExperimentSet(3, 0.0, SET3_DISTURBANCE_V, SET3_ON_S, SET3_OFF_S)
    raise ConfigError(f"set: unknown test set {number!r}; choose 1, 2 or 3")


@dataclass(frozen=True)
class BusConfig:
    interface: Annotated[Literal[BUS_INTERFACES], _f(desc="the python-can interface")] = "virtual"
    channel: Annotated[str, _f(desc="its channel (vcan0, a hostbus name, a multicast group, ...)",
                               min_length=1)] = "hil"
    fd: Annotated[bool, _f(desc="CAN FD frames")] = True
    # The physical bus the user deploys on; vcan has no bit timing, so the schedule is checked
    # against these figures.
    bitrate: Annotated[int, _f("bit/s", "nominal bit rate of the physical bus", gt=0, le=1_000_000)] = 1_000_000
    data_bitrate: Annotated[int, _f("bit/s", "CAN FD data bit rate", gt=0, le=12_000_000)] = 8_000_000
    netns: Annotated[str | None, _f(desc="set by hil run when it made a private namespace")] = None

    @classmethod
    def parse(cls, spec: str, **kw) -> BusConfig:
        interface, _, channel = spec.partition(":")
        if interface not in BUS_INTERFACES:
            raise BusError(f"bus {spec!r}: interface {interface!r} is not one of {', '.join(BUS_INTERFACES)}")
        if not channel:
            channel = {"socketcan": "vcan0", "hostbus": "hil", "udp_multicast": UDP_GROUP, "virtual": "hil"}[interface]
        return cls(interface=interface, channel=channel, **kw)

    @property
    def spec(self) -> str:
        return f"{self.interface}:{self.channel}"

    @property
    def in_process(self) -> bool:
        """Both roles run as threads of one process (python-can `virtual`): polling for a frame only
        fights the other role for the GIL."""
        return self.interface == "virtual"

    @property
    def kernel_filters(self) -> bool:
        """The bus filters received frames below Python (socketcan: kernel filters). Elsewhere
        python-can filters in Python, and a recv(0) that meets a filtered-out frame returns None
        with more frames queued behind it, so the cyclic path filters for itself. The host
        transport filters inside the bus with the same semantics."""
        return self.interface in ("socketcan", "hostbus")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class EnvelopeLimits:
    """The master's safety envelope (controller_rt.envelope). Defaults well outside every lockstep
    case of the paper's matrix (worst: following error 3.2 mm, contour error 99 µm, speed 1.09
    m/s, all PID on the ellipse with the payload), and well inside the gantry's travel."""

    contour_error_m: Annotated[float, _f("m", "|eps_c| limit", gt=0)] = 1e-3
    following_error_m: Annotated[float, _f("m", "|q - q_d| limit", gt=0)] = 10e-3
    speed_mps: Annotated[float, _f("m/s", "|q'| limit", gt=0)] = 2.0
    x_range_m: Annotated[tuple[float, float], _f("m", "software position limits of x")] = (-0.3, 0.3)
    y_range_m: Annotated[tuple[float, float], _f("m", "software position limits of y")] = (-0.1, 0.5)
    stale_cycles: Annotated[int, _f(desc="cycles in a row without a fresh TPDO (25: 5 ms at 0.2 ms)",
                                    ge=1)] = 25

    @classmethod
    def from_dict(cls, data: dict | None) -> EnvelopeLimits:
        data = dict(data or {})
        check(cls, data)
        return cls(**{k: tuple(v) if k.endswith("_range_m") else v for k, v in data.items()})


@dataclass
class RunConfig:
    """Every field with its type, range and unit, in one place (pydantic validates a file, the
    CLI's values and the compose file's commands against it; `hil config --schema` prints it)."""

    controller: Annotated[str, _f(desc="the control law: pid, arc, dcarc (C1, C2, C3), a law registered under "
                                          "the entry points hil.laws, or a file path/to/law.py[:NAME]",
                                  min_length=1)] = "dcarc"
    contour: Annotated[Literal["circle", "ellipse"], _f(desc="the desired contour, eq. (39) or (40)")] = "circle"
    set: Annotated[Literal[1, 2, 3], _f(desc="the paper's test set (Section VI)")] = 1
    duration: Annotated[float, _f("s", "simulated time; inf: until Ctrl-C or a fault", gt=0)] = 6.5
    period: Annotated[float, _f("s", "control period Ts", gt=0, le=0.01)] = PAPER_PERIOD_S
    mode: Annotated[Literal["lockstep", "realtime"], _f(desc="virtual time, or SYNC on the wall clock")] = "lockstep"
    profile: Annotated[Literal["classical", "fd"], _f(desc="the CAN schedule (hil.can.schedule)")] = "fd"
    fmu: Annotated[str | None, _f(desc="a user FMU; None builds ours")] = None
    fmi_version: Annotated[Literal[2, 3], _f(desc="FMI version of our FMU")] = 2
    plant_parameters: Annotated[dict[str, float], _f(desc="FMU parameter overrides (names: README)")] = field(
        default_factory=dict)
    out: Annotated[str | None, _f(desc="output directory")] = None
    # the paper's gains are for Ts = 0.2 ms; `--rescale-gains` sets 0.2 ms / period
    gain_scale: Annotated[float, _f(desc="bandwidth scale of the paper's gains", gt=0, le=10)] = 1.0
    bus: Annotated[dict[str, Any], _f(desc="the bus: BusConfig's fields")] = field(default_factory=dict)
    node_ids: Annotated[list[Annotated[int, Field(ge=1, le=127)]] | None,
                        _f(desc="CANopen node IDs: classical one per axis (1, 2), fd one (1)")] = None
    allow_overload: Annotated[bool, _f(desc="run a schedule that does not fit the physical bus")] = False
    heartbeat_ms: Annotated[int, _f("ms", "the drives' producer heartbeat (0x1017)", ge=1, le=65535)] = 100
    consumer_timeout_ms: Annotated[int, _f("ms", "the drives' consumer time for the master (0x1016)", ge=1,
                                            le=65535)] = 1000
    boot_timeout: Annotated[float, _f("s", "how long a drive may take to boot", gt=0, le=600)] = 10.0
    run_id: Annotated[str | None, _f(desc="the run's id on the telemetry hub")] = None
    telemetry_hub: Annotated[str | None, _f(desc="the Zenoh hub the logger hosts (loopback); None: no "
                                                   "telemetry")] = "tcp/127.0.0.1:7447"
    telemetry_connect: Annotated[list[str] | None, _f(desc="the endpoints the roles connect to")] = None
    plots: Annotated[bool, _f(desc="the logger draws the PNG figures after the indexes (the plots extra); "
                                   "false: `hil report RECORDING` draws them later")] = True
    telemetry_credentials: Annotated[str | None, _f(desc="the run's credentials file (mode 0600, made by "
                                                           "`hil run`): only the roles log in to publish")] = None
    # waking a blocked process costs tens of µs on a small VM, and polling wins where each spinning
    # process has a core: the controller polls for its TPDOs through the first 80 µs after its
    # SYNC instead of paying a wake-up (docs/realtime.md). The plant answers within a few µs in
    # most cycles, which end the poll there; the window is for the ones where the plant's own
    # wake-up came late.
    poll_us: Annotated[int, _f("µs", "receivers poll this long before they block", ge=0, le=100_000)] = 80
    rt_priority: Annotated[int | None, _f(desc="SCHED_FIFO priority of the controller (plant: one less)",
                                          ge=0, le=98)] = None
    # the deliberately broken loops the timing tests must fail: "naive" (time.sleep(Ts)),
    # "catchup" (after a stall, the missed SYNCs in a burst)
    clock: Annotated[Literal["deadline", "naive", "catchup"], _f(desc="the realtime loop's clock")] = "deadline"
    slow_every: Annotated[int, _f(desc="a deliberately slow law: every Nth cycle ...", ge=0)] = 0
    slow_us: Annotated[int, _f("µs", "... spends this much longer", ge=0, le=1_000_000)] = 0
    pipeline: Annotated[bool, _f(desc="realtime: the law uses the previous SYNC's TPDO (two periods of "
                                         "delay)")] = False
    controller_cpu: Annotated[int | None, _f(desc="CPU of the controller's loop", ge=0)] = None
    plant_cpu: Annotated[int | None, _f(desc="CPU of the plant", ge=0)] = None
    tpdo_stamp: Annotated[bool, _f(desc="map the SYNC counter echo and latch time stamp into the TPDO "
                                           "where the drive has them")] = True
    envelope: Annotated[dict[str, Any], _f(desc="the master's safety envelope: EnvelopeLimits' fields")] = field(
        default_factory=dict)
    faults: Annotated[list[dict[str, Any]], _f(desc="faults to inject (hil.faults, as hil run --fault parses "
                                                     "them)")] = field(default_factory=list)
    drives: Annotated[str, _f(desc="the master's drive description (hil.drives): a preset (bench, drive-1ms, "
                                      "drive-250us) or a TOML file")] = "bench"
    sim_drives: Annotated[str | None, _f(desc="the simulated drives' own description (default: drives); one "
                                              "that differs is a mismatch the master refuses at boot")] = None
    gains: Annotated[str | None, _f(desc="a gains file (hil tune) in place of the paper's gains")] = None

    def validate(self) -> RunConfig:
        """Check every field against the schema; a ConfigError names the field, the value and
        what was expected."""
        check(RunConfig, self.to_dict())
        check(BusConfig, self.bus)
        check(EnvelopeLimits, self.envelope)
        check_law_name(self.controller)  # what the file defines is the CLI's check (controller_rt.laws.find_law)
        if self.gain_scale != 1.0 and self.controller not in CONTROLLERS:
            raise ConfigError(f"controller {self.controller!r}: --rescale-gains knows the paper's laws only; "
                              "give this law the gains of its period")
        self.drive_description()
        sim = self.sim_drive_description()
        if sim.x.position_unit_m != sim.y.position_unit_m:
            raise ConfigError(f"sim_drives {sim.name!r}: the simulated axes need one position unit (the FMU has one "
                              f"encoder), not {sim.x.position_unit_m:g} and {sim.y.position_unit_m:g} m")
        return self

    def absolute_paths(self, base: str | Path | None = None) -> RunConfig:
        """The user's paths (out, fmu, gains, a drive description that is a file) made absolute
        against `base` (default: this process's working directory), in place. The supervisor does
        this once, before any role gets the configuration: the roles run in another directory."""
        root = Path.cwd() if base is None else Path(base)

        def absolute(p: str | None) -> str | None:
            return str((root / Path(p).expanduser()).resolve()) if p else p  # None, "": not given

        self.out, self.fmu, self.gains = absolute(self.out), absolute(self.fmu), absolute(self.gains)
        if is_law_file(self.controller):  # a law of the user's, in a file
            path, sep, attr = self.controller.partition(":")
            self.controller = absolute(path) + sep + attr
        # a preset is a name, not a path
        self.drives = self.drives if self.drives in PRESETS else absolute(self.drives)
        self.sim_drives = self.sim_drives if self.sim_drives in PRESETS else absolute(self.sim_drives)
        return self

    @property
    def cycles(self) -> int | None:
        """Cycles in the run; None for a run with no end (duration inf: until Ctrl-C or a fault)."""
        return None if math.isinf(self.duration) else round(self.duration / self.period)

    @property
    def experiment_set(self) -> ExperimentSet:
        return experiment_set(self.set)

    def plant_parameter_values(self) -> dict[str, float]:
        """FMU parameters for this run: the set's payload, the simulated drives' encoder (one
        position unit of 0x6064), then the user's overrides."""
        params = {"payload_kg": self.experiment_set.payload_kg}
        unit = self.sim_drive_description().x.position_unit_m
        if unit != ENCODER_RESOLUTION_M:
            params["encoder_resolution"] = unit
        params.update(self.plant_parameters)
        return params

    def drive_description(self) -> DriveDescription:
        """What the master believes about the drives (hil.drives)."""
        return load_description(self.drives)

    def sim_drive_description(self) -> DriveDescription:
        """What the simulated drives are (their objects and their physics)."""
        return load_description(self.sim_drives if self.sim_drives is not None else self.drives)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any], required: tuple[str, ...] = ()) -> RunConfig:
        check(cls, data, required)
        return cls(**data).validate()


# A run configuration file says which case it runs; the CLI has defaults for everything.
FILE_REQUIRED = ("controller", "contour", "set", "duration", "period", "mode", "profile", "bus")


def schema_json() -> dict:
    """The JSON schema of the run configuration and its sections."""
    return {name: adapter(cls).json_schema() for name, cls in (("run", RunConfig), ("bus", BusConfig),
                                                                ("envelope", EnvelopeLimits))}


SECTIONS.update({RunConfig: "", BusConfig: "bus", EnvelopeLimits: "envelope"})


def load_config(path) -> RunConfig:
    """The run configuration in a JSON file (as `hil run` writes it); errors name the file."""

    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read the run configuration: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the run configuration must be a JSON object")
    try:
        return RunConfig.from_dict(data, required=FILE_REQUIRED)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def parse_nodes(text: str) -> list[int]:
    """`--nodes 1,2` -> [1, 2] (decimal or 0x hex)."""
    try:
        return [int(n, 0) for n in text.split(",")]
    except ValueError:
        raise ConfigError(f"--nodes: {text!r} is not a comma-separated list of node IDs") from None

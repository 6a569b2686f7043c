"""One simulated CiA 402 drive node: NMT slave, object dictionary behind an SDO server, the CiA 402
device control of each of its axes, and the drive's communication monitors. No bus and no clock
here: `plant.py` feeds it frames and the time they came (the drive's clock, in µs).

What the drive is comes from its description (hil.drives.AxisDrive, one per axis): the values of
0x6072, 0x6076, 0x60B2 and the factor group, its shortest SYNC period, whether it watches the
SYNC, the optional objects it lacks (`absent_objects`), whether 0x2100 is the SYNC counter echo,
and when a synchronous RPDO's controlword takes effect: at the next SYNC, the last one winning,
as CiA 301 lets a real drive (`transitions = "at_sync"`), or as it comes (a lenient drive). The monitors, each reported once per episode as a `CommError` for the plant to send as EMCY
and to answer with the reaction of 0x6007 (`react`):

- RPDO deadline (CiA 301): 0x1400:05 ms after the last RPDO, from the first one on -> 0x8250;
- SYNC timeout (as CANopenNode): 1.5 x 0x1006 after the last SYNC, from the first one in
  OPERATIONAL on, on a drive with a minimum cycle (the bench's own drive has none) -> 0x8100;
- synchronous window 0x1007: an RPDO later than the window after its SYNC is not processed ->
  0x8200, once until an RPDO comes in the window again;
- heartbeat consumer 0x1016 (plant.py keeps its clock) -> 0x8130.
"""
from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

from canopen.objectdictionary import ODArray, ODRecord, ODVariable

from hil.can import cia
from hil.can import schedule as cs
from hil.can.cia import (
    ABORT_LENGTH,
    ABORT_NO_OBJECT,
    ABORT_NO_SUBINDEX,
    ABORT_NOT_MAPPABLE,
    ABORT_READ_ONLY,
    ABORT_VALUE_RANGE,
    ABORT_VALUE_TOO_LOW,
    ABORT_WRITE_ONLY,
)
from hil.drives import PRESETS, AxisDrive

from . import object_dictionary as odx
from .cia402 import Cia402Drive, Command
from .sdo_server import SdoAbort, SdoServer

log = logging.getLogger("hil.plant")

SYNC_TIMEOUT_FACTOR = 1.5  # of 0x1006, as CANopenNode
COMMUNICATION_AREA = range(0x1000, 0x2000)  # what NMT reset communication restores (CiA 301)
REACTIONS = {cia.AOC_NO_ACTION: "no action", cia.AOC_FAULT: "fault", cia.AOC_DISABLE_VOLTAGE: "disable voltage",
             cia.AOC_QUICK_STOP: "quick stop"}


@dataclass(frozen=True)
class CommError:
    """A communication error a monitor found: the EMCY code, the detection's name, what it
    measured (µs, the EMCY's manufacturer-specific field) and a sentence."""

    code: int
    what: str
    info_us: int
    reason: str


class DriveNode:
    def __init__(self, node_id: int, axes: tuple[int, ...], drives: Sequence[AxisDrive] | None = None):
        self.node_id = node_id
        self.axes = axes  # gantry axes served, 0 = x, 1 = y; local axis a is axes[a]
        self.drives = tuple(drives) if drives is not None else tuple(PRESETS["bench"].axes[a] for a in axes)
        self.od = odx.load_od(node_id, len(axes), axes=self.drives)
        # what this drive is beyond its units (hil.drives.AxisDrive): the optional objects it
        # lacks, whether it has the SYNC counter echo, and when an RPDO's controlword takes effect
        self.absent = frozenset().union(*(d.absent() for d in self.drives))
        self.echo = all(d.sync_counter_echo for d in self.drives)
        self.strict = any(d.transitions == "at_sync" for d in self.drives)
        self.held: tuple[int, ...] | None = None  # strict: the controlwords of the last RPDO since the SYNC
        self.defaults: dict[tuple[int, int], object] = {}
        for obj in self.od.values():
            for var in (obj.values() if isinstance(obj, (ODRecord, ODArray)) else [obj]):
                if isinstance(var, ODVariable) and var.default is not None:
                    self.defaults[(var.index, var.subindex)] = var.default
        self.values = dict(self.defaults)
        # the drive's timing: SYNC periods in multiples of its minimum cycle (0: any period)
        self.min_cycle_us = round(max(d.min_cycle_s for d in self.drives) * 1e6)
        self.sync_timeout_factor = SYNC_TIMEOUT_FACTOR if self.min_cycle_us else 0.0
        self.cia402 = [Cia402Drive() for _ in axes]
        self.target_torque = [0] * len(axes)
        self.position = [0] * len(axes)  # latched encoder counts, 0x6064
        self.stamp_us = 0  # the latch time of the last SYNC on the drive's clock, 0x1013
        self.sync_counter = 0  # the counter of the last SYNC, 0x2100
        self.stamped = False
        self.velocity = [0] * len(axes)  # counts/s, 0x606C
        self.nmt_state = cia.PRE_OPERATIONAL
        self.sdo = SdoServer(self._read, self._write, self._check_write)
        self._limits()
        self._clear_monitors()

    # -- NMT -----------------------------------------------------------------------------------
    def on_nmt(self, command: int) -> bool:
        """Apply an NMT command; True when the node must send a boot-up message."""
        if command == cia.NMT_START:
            problem = self.mapping_problem()
            if problem:
                log.error("node %d: refuses to start: %s", self.node_id, problem)
                return False
            if self.nmt_state != cia.OPERATIONAL:
                self._clear_monitors()
            self.nmt_state = cia.OPERATIONAL
        elif command == cia.NMT_STOP:
            self.nmt_state = cia.STOPPED
            self._clear_monitors()
        elif command == cia.NMT_ENTER_PRE_OPERATIONAL:
            self.nmt_state = cia.PRE_OPERATIONAL
            self._clear_monitors()
        elif command in (cia.NMT_RESET_NODE, cia.NMT_RESET_COMMUNICATION):
            self.reset(application=command == cia.NMT_RESET_NODE)
            return True
        return False

    def reset(self, application: bool) -> None:
        """NMT reset: communication restores the communication objects (0x1000..0x1FFF) to their
        power-on values, application (reset node) every object and the device control."""
        for key, value in self.defaults.items():
            if application or key[0] in COMMUNICATION_AREA:
                self.values[key] = value
        if application:
            self.reset_device_control()
            self._limits()
        self.nmt_state = cia.PRE_OPERATIONAL
        self._clear_monitors()

    def _layouts(self, rec: int) -> list[list[int]]:
        """The mappings this drive runs for 0x1600 or 0x1A00 (the TPDO plain or stamped)."""
        n, fd = len(self.axes), len(self.axes) == 2
        if rec == cia.RPDO1_MAPPING:
            return [cs.rpdo_mapping(n)]
        return [cs.tpdo_mapping(n, stamped, fd) for stamped in ((False, True) if self.echo else (False,))]

    def mapping_problem(self) -> str | None:
        """Why the configured PDO mapping is not a cyclic synchronous torque layout, or None; sets
        `stamped` (the TPDO carries the SYNC counter echo and the time stamp)."""
        for what, rec in (("RPDO1", cia.RPDO1_MAPPING), ("TPDO1", cia.TPDO1_MAPPING)):
            have = [self.values.get((rec, s), 0) for s in range(1, self.values.get((rec, 0), 0) + 1)]
            layouts = self._layouts(rec)
            if have not in layouts:
                runs = " or ".join("[" + ", ".join(f"0x{v:08X}" for v in want) + "]" for want in layouts)
                return f"{what} mapping 0x{rec:04X} is [{', '.join(f'0x{v:08X}' for v in have)}], the drive runs {runs}"
            if rec == cia.TPDO1_MAPPING:
                self.stamped = len(layouts) > 1 and have == layouts[1]
        return None

    @property
    def heartbeat_period_s(self) -> float:
        return self.values.get((cia.PRODUCER_HEARTBEAT_TIME, 0), 0) / 1000.0

    def consumer_heartbeat(self) -> tuple[int, float] | None:
        """(producer node id, timeout s) of 0x1016 sub1, or None when not configured."""
        v = self.values.get((cia.CONSUMER_HEARTBEAT_TIME, 1), 0)
        node, ms = (v >> 16) & 0x7F, v & 0xFFFF
        return (node, ms / 1000.0) if node and ms else None

    # -- cyclic -------------------------------------------------------------------------------
    def on_rpdo(self, controlwords, torques, at_once: bool = False) -> None:
        """An RPDO processed: its torques, and its controlwords at once where the drive is lenient
        or `at_once` (the native loop held the frame to the SYNC already), else at the next SYNC
        (`at_sync`), the last RPDO before it winning (CiA 301 synchronous RPDO)."""
        for a, tq in enumerate(torques):
            self.target_torque[a] = tq
        if self.strict and not at_once:
            self.held = tuple(controlwords)
            return
        for a, cw in enumerate(controlwords):
            self.cia402[a].on_controlword(cw)

    def at_sync(self) -> None:
        """A SYNC: the controlwords held since the last one take effect."""
        if self.held is not None:
            held, self.held = self.held, None
            for a, cw in enumerate(held):
                self.cia402[a].on_controlword(cw)

    def torque_limits(self, a: int) -> tuple[int, int]:
        """(torque offset 0x60B2, max torque 0x6072) of axis `a` [per mille]."""
        return self._offset[a], self._max[a]

    def applied_torque(self, a: int) -> int:
        """The torque demand the power stage applies [‰]: nothing unless Operation Enabled in CST;
        target torque plus the torque offset 0x60B2, limited to ±0x6072 (CiA 402 torque limiting
        acts on the demand)."""
        if not self.cia402[a].torque_enabled:
            return 0
        demand = self.target_torque[a] + self._offset[a]
        limit = self._max[a]
        return limit if demand > limit else -limit if demand < -limit else demand

    def statuswords(self) -> list[int]:
        return [d.statusword for d in self.cia402]

    def reset_device_control(self) -> None:
        """After a reset the device control starts again: SWITCH ON DISABLED, mode not set."""
        self.cia402 = [Cia402Drive() for _ in self.axes]
        self.held = None
        self.target_torque = [0] * len(self.axes)

    def complete_quick_stop(self) -> None:
        """The simulator's quick stop takes the torque off at once (CST with no quick-stop ramp):
        each axis in QUICK STOP ACTIVE goes on to SWITCH ON DISABLED (transition 12)."""
        for d in self.cia402:
            d.complete_quick_stop()

    def fault(self, code: int) -> None:
        for d in self.cia402:
            d.fault(code)
            d.complete_fault_reaction()
        self.values[(cia.ERROR_REGISTER, 0)] = cia.ERROR_REGISTER_GENERIC

    # -- communication monitors (times in µs on the drive's clock) --------------------------------
    def _clear_monitors(self) -> None:
        self.sync_at: int | None = None   # the last SYNC in OPERATIONAL; None: SYNC timeout not armed
        self.rpdo_at: int | None = None   # the last RPDO processed; None: deadline not armed
        self.last_sync_us: int | None = None  # the last SYNC, in any state (the window's start)
        self._sync_lost = self._rpdo_lost = self._outside_window = False
        self.rpdo_fresh = False           # an RPDO came since the last SYNC
        self.held = None                  # a held controlword does not outlive an NMT state change
        self.cycles = 0                   # SYNCs answered since NMT start

    def abort_option(self, a: int) -> int:
        return self.values.get((cia.axis_index(cia.ABORT_CONNECTION_OPTION, a), 0), cia.AOC_FAULT)

    @property
    def cycle_period_us(self) -> int:
        return self.values.get((cia.COMMUNICATION_CYCLE_PERIOD, 0), 0)

    @property
    def window_us(self) -> int:
        return self.values.get((cia.SYNCHRONOUS_WINDOW_LENGTH, 0), 0)

    @property
    def deadline_us(self) -> int:
        return 1000 * self.values.get((cia.RPDO1_COMMUNICATION, cia.RPDO_EVENT_TIMER), 0)

    def next_check_us(self) -> int | None:
        """When a monitor runs out next if nothing comes (for the plant's loop to wake then)."""
        due = []
        if self.sync_at is not None and not self._sync_lost and self.sync_timeout_factor and self.cycle_period_us:
            due.append(self.sync_at + int(self.sync_timeout_factor * self.cycle_period_us))
        if self.rpdo_at is not None and not self._rpdo_lost and self.deadline_us:
            due.append(self.rpdo_at + self.deadline_us)
        return min(due, default=None)

    def expired(self, now_us: int) -> list[CommError]:
        """The monitors that ran out by `now_us` (each once, until its frame comes again)."""
        if self.nmt_state != cia.OPERATIONAL:
            return []
        out = []
        period = self.cycle_period_us
        if self.sync_at is not None and not self._sync_lost and self.sync_timeout_factor and period:
            gap = now_us - self.sync_at
            if gap > self.sync_timeout_factor * period:
                self._sync_lost = True
                out.append(CommError(cia.EMCY_COMMUNICATION, "sync_timeout", gap,
                                     f"no SYNC for {gap} µs (SYNC timeout {self.sync_timeout_factor:g} x 0x1006 "
                                     f"= {self.sync_timeout_factor * period:.0f} µs)"))
        deadline = self.deadline_us
        if self.rpdo_at is not None and not self._rpdo_lost and deadline:
            gap = now_us - self.rpdo_at
            if gap > deadline:
                self._rpdo_lost = True
                out.append(CommError(cia.EMCY_RPDO_TIMEOUT, "rpdo_deadline", gap,
                                     f"no RPDO for {gap} µs (event timer 0x1400:05 = {deadline // 1000} ms)"))
        return out

    def saw_sync(self, now_us: int) -> None:
        self.last_sync_us = now_us
        if self.nmt_state == cia.OPERATIONAL:
            self.sync_at = now_us
            self._sync_lost = False

    def saw_rpdo(self, now_us: int) -> None:
        """An RPDO was processed at `now_us` (the native loop took it in its window)."""
        self._outside_window = False
        self.rpdo_at = now_us
        self._rpdo_lost = False
        self.rpdo_fresh = True

    def rpdo_window(self, now_us: int) -> CommError | None:
        """An RPDO came at `now_us`: None if it is to be processed (then the deadline restarts),
        else why not (the synchronous window 0x1007 had closed), the first of an episode only
        with a reason (later ones: an empty one)."""
        window = self.window_us
        if window and self.last_sync_us is not None and now_us - self.last_sync_us > window:
            late = now_us - self.last_sync_us
            first, self._outside_window = not self._outside_window, True
            return CommError(cia.EMCY_SYNC_WINDOW, "rpdo_outside_window", late,
                             f"RPDO {late} µs after its SYNC, outside the synchronous window 0x1007 = {window} µs"
                             if first else "")
        self._outside_window = False
        self.rpdo_at = now_us
        self._rpdo_lost = False
        self.rpdo_fresh = True
        return None

    def react(self, code: int) -> list[str]:
        """The reaction of 0x6007 of each axis to a communication error `code`: what each did."""
        self.values[(cia.ERROR_REGISTER, 0)] = (self.values.get((cia.ERROR_REGISTER, 0), 0)
                                                | cia.ERROR_REGISTER_GENERIC | cia.ERROR_REGISTER_COMMUNICATION)
        done = []
        for a, d in enumerate(self.cia402):
            option = self.abort_option(a)
            if option == cia.AOC_FAULT:
                d.fault(code)
                d.complete_fault_reaction()
            elif option == cia.AOC_DISABLE_VOLTAGE:
                d.command(Command.DISABLE_VOLTAGE)
            elif option == cia.AOC_QUICK_STOP:
                d.command(Command.QUICK_STOP)
            done.append(REACTIONS.get(option, "no action"))
        return done

    # -- object dictionary --------------------------------------------------------------------
    def _limits(self) -> None:
        """The power stage's copies of 0x6072 and 0x60B2 (read in every cycle)."""
        n = len(self.axes)
        self._max = [self.values.get((cia.axis_index(cia.MAX_TORQUE, a), 0), 0) for a in range(n)]
        self._offset = [self.values.get((cia.axis_index(cia.TORQUE_OFFSET, a), 0), 0) for a in range(n)]

    def _var(self, index: int, sub: int) -> ODVariable:
        base = self._axis_of(index)[0]
        if index not in self.od or (base, None) in self.absent:
            raise SdoAbort(ABORT_NO_OBJECT, f"0x{index:04X}")
        obj = self.od[index]
        if isinstance(obj, ODVariable):
            if sub != 0:
                raise SdoAbort(ABORT_NO_SUBINDEX, f"0x{index:04X}sub{sub}")
            return obj
        # an ARRAY has the sub-indices its sub 0 counts (canopen's ODArray makes up any other)
        beyond = isinstance(obj, ODArray) and sub > (obj.subindices[0].default or 0)
        if sub not in obj or beyond or (base, sub) in self.absent:
            raise SdoAbort(ABORT_NO_SUBINDEX, f"0x{index:04X}sub{sub}")
        return obj[sub]

    def _axis_of(self, index: int) -> tuple[int, int]:
        """(base CiA 402 index, local axis) of an axis object."""
        for a in range(len(self.axes)):
            base = index - cia.AXIS_OFFSET * a
            if base in odx.AXIS_OBJECTS:
                return base, a
        return index, -1

    def _read(self, index: int, sub: int) -> bytes:
        var = self._var(index, sub)
        if var.access_type == "wo":
            raise SdoAbort(ABORT_WRITE_ONLY)
        base, a = self._axis_of(index)
        value = {
            cia.STATUSWORD: lambda: self.cia402[a].statusword,
            cia.CONTROLWORD: lambda: self.cia402[a].controlword,
            cia.MODES_OF_OPERATION_DISPLAY: lambda: self.cia402[a].mode_of_operation_display,
            cia.MODES_OF_OPERATION: lambda: self.cia402[a].mode_of_operation,
            cia.POSITION_ACTUAL_VALUE: lambda: self.position[a],
            cia.VELOCITY_ACTUAL_VALUE: lambda: self.velocity[a],
            cia.TARGET_TORQUE: lambda: self.target_torque[a],
            cia.ERROR_CODE: lambda: self.cia402[a].error_code,
        }.get(base) if a >= 0 else {
            cia.HIGH_RESOLUTION_TIME_STAMP: lambda: self.stamp_us & 0xFFFFFFFF,
            cia.SYNC_COUNTER_ECHO: lambda: self.sync_counter if self.echo else odx.VENDOR_TEMPERATURE_C,
        }.get(index)
        return var.encode_raw(value() if value else self.values.get((index, sub), 0))

    def _check_write(self, index: int, sub: int) -> None:
        if self._var(index, sub).access_type in ("ro", "const"):
            raise SdoAbort(ABORT_READ_ONLY, f"0x{index:04X}sub{sub}")

    def _write(self, index: int, sub: int, data: bytes) -> None:
        var = self._var(index, sub)
        if var.access_type in ("ro", "const"):
            raise SdoAbort(ABORT_READ_ONLY, f"0x{index:04X}sub{sub}")
        size = var.STRUCT_TYPES[var.data_type].size if var.data_type in var.STRUCT_TYPES else None
        if size is not None and len(data) != size:
            raise SdoAbort(ABORT_LENGTH, f"0x{index:04X}sub{sub} takes {size} bytes, got {len(data)}")
        value = var.decode_raw(data)
        base, a = self._axis_of(index)
        if a >= 0 and base == cia.CONTROLWORD:
            self.cia402[a].on_controlword(value)
        elif a >= 0 and base == cia.MODES_OF_OPERATION:
            try:
                self.cia402[a].set_mode_of_operation(value)
            except ValueError as exc:
                raise SdoAbort(ABORT_VALUE_RANGE, f"0x6060 = {value}: {exc}; this drive runs "
                               f"cyclic synchronous torque ({cia.MODE_CST})") from None
        elif a >= 0 and base == cia.TARGET_TORQUE:
            self.target_torque[a] = value
        elif a >= 0 and base == cia.ABORT_CONNECTION_OPTION and value not in REACTIONS:
            raise SdoAbort(ABORT_VALUE_RANGE, f"0x{index:04X} = {value}: this drive does 0 (no action), 1 (fault), "
                                              "2 (disable voltage) or 3 (quick stop)")
        elif index == cia.COMMUNICATION_CYCLE_PERIOD and value and self.min_cycle_us:
            if value < self.min_cycle_us:
                raise SdoAbort(ABORT_VALUE_TOO_LOW, f"0x1006 = {value} µs: this drive's shortest cycle is "
                                                    f"{self.min_cycle_us} µs")
            if value % self.min_cycle_us:
                raise SdoAbort(ABORT_VALUE_RANGE, f"0x1006 = {value} µs: this drive runs multiples of "
                                                  f"{self.min_cycle_us} µs")
        elif index in (cia.RPDO1_MAPPING, cia.TPDO1_MAPPING) and sub > 0 and value:
            allowed = {e for layout in self._layouts(index) for e in layout}
            if value not in allowed:
                raise SdoAbort(ABORT_NOT_MAPPABLE, f"0x{value:08X} in 0x{index:04X}")
        self.values[(index, sub)] = value
        if a >= 0 and base in (cia.MAX_TORQUE, cia.TORQUE_OFFSET):
            self._limits()

"""Boot and shutdown of the drives, with the `canopen` package: NMT, SDO configuration and the
CiA 402 state machine up to Operation Enabled. Only standard CiA 301/402 objects are used, so a
real CiA 402 drive boots the same way. The cyclic path (cyclic.py) does not use canopen.
"""
from __future__ import annotations

import logging
import math
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal, overload

import can
import canopen
from canopen.profiles.p402 import State402
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from hil.can import cia
from hil.can import schedule as cs
from hil.drives import CST_SUPPORTED_BIT, PRESETS, DriveDescription, mismatches
from hil.errors import ConfigError, DriveError

log = logging.getLogger("hil.controller")

MASTER_NODE_ID = 0x7F  # the master's own heartbeat is 0x77F


class BootError(DriveError):
    """The drives could not be brought to Operation Enabled; the message says which node and why."""


def period_exponent(period_s: float) -> tuple[int, int]:
    """0x60C2 interpolation time period: value (U8) and exponent (I8) with value * 10^exp = period."""
    for exp in range(-6, 1):
        value = period_s / 10.0 ** exp
        if value <= 255 and abs(value - round(value)) < 1e-9 * max(1.0, value):
            return round(value), exp
    raise ConfigError(f"period {period_s} s has no exact 0x60C2 representation")


def state_of(statusword: int) -> str:
    for name, (mask, value) in State402.SW_MASK.items():
        if statusword & mask == value:
            return name
    return f"UNKNOWN (0x{statusword:04X})"


def emcy_note(last_emcy: dict[int, list[int]], node: int) -> str:
    """", EMCY 0xA, 0xB from node N" for a stop's message: the stopping node's EMCY codes, the
    most recent last (the reaction's own and what came around it, a late RPDO's 0x8200 say), else
    those of the node heard from last; "" where none came."""
    if not last_emcy:
        return ""
    sender = node if node in last_emcy else next(reversed(last_emcy))
    return f", EMCY {', '.join(f'0x{c:04X}' for c in last_emcy[sender])} from node {sender}"


def note_emcy(last_emcy: dict[int, list[int]], node: int, code: int, keep: int = 4) -> None:
    """Keep `code` as node's most recent EMCY (each code once, the last `keep`), and the node as
    the one heard from last."""
    codes = [c for c in last_emcy.pop(node, []) if c != code]
    last_emcy[node] = [*codes[-(keep - 1):], code]


CONFIRM_TIMEOUT_S = 0.5  # after a fault, how long the master repeats Shutdown until the drives confirm
# the objects the master reads at boot: their CiA 402 data types (struct formats) and names
OBJECT_FORMATS = {0x6076: "I", 0x6072: "H", 0x60B2: "h", 0x608F: "I", 0x6091: "I", 0x6092: "I", 0x6502: "I"}
OBJECT_NAMES = {0x6076: "rated torque", 0x6072: "max torque", 0x60B2: "torque offset",
                0x608F: "position encoder resolution", 0x6091: "gear ratio", 0x6092: "feed constant",
                0x6502: "supported drive modes"}

# The SDO aborts (CiA 301, table of SDO abort codes) by which a drive says an object is not there
# for this access: no such object, no such sub-index, or an access it does not support. For an
# optional object that is "the drive does not have it": noted, not fatal. Any other abort (a value
# out of range, the device state, a hardware error, ...) refuses what the master needs and stops the
# boot. "Attempt to write a read-only object" (0x06010002) says the object is there with a fixed
# value: fine where that value is the one the master wanted, else fatal (`_write_optional`).
ABSENT_ABORTS = {cia.ABORT_NO_OBJECT: "object does not exist", cia.ABORT_NO_SUBINDEX: "sub-index does not exist",
                 cia.ABORT_UNSUPPORTED_ACCESS: "unsupported access to an object"}


@dataclass(frozen=True)
class Setting:
    """One object the master writes at boot where the drive has it: `without` says what its
    absence costs (the note in the run's record)."""

    index: int
    sub: int
    fmt: str
    value: int
    what: str
    without: str
    clock_bound: str = ""  # a monitor of the drive's clock (its name): off in lockstep

    @property
    def name(self) -> str:
        return f"0x{self.index:04X}:{self.sub:02X}"

class DrivesLeftEnabled(DriveError):
    """A normal end left a drive enabled: the run exits non-zero, naming it."""


class DriveMaster:
    """The canopen side of the controller: one RemoteNode per drive node, SDO only."""

    def __init__(self, bus: can.BusABC, profile, period: float,
                 heartbeat_ms: int = 100, consumer_timeout_ms: int = 1000, sdo_timeout: float = 0.5,
                 drives: DriveDescription | None = None, lockstep: bool = False):
        self.bus = bus
        self.drives = drives or PRESETS["bench"]
        self.profile = profile
        self.period = period
        self.lockstep = lockstep  # SYNCs paced by the slowest answer: the drives' clock-bound monitors stay off
        self.heartbeat_ms = heartbeat_ms
        self.consumer_timeout_ms = consumer_timeout_ms
        self.network = canopen.Network()
        self.network.bus = bus
        n_axes = 2 if len(profile.node_ids) == 1 else 1
        self.axes_per_node = n_axes
        self.nodes = []
        for node_id in profile.node_ids:
            # No EDS needed: every object used is standard, with its CiA 301/402 data type below.
            node = canopen.RemoteNode(node_id, canopen.ObjectDictionary())
            node.sdo.RESPONSE_TIMEOUT = sdo_timeout
            self.network.add_node(node)
            self.nodes.append(node)
        self._heartbeat_task: can.broadcastmanager.CyclicSendTaskABC | None = None
        self.cycles_done = 0  # set by the cyclic path: the shutdown SYNC carries the next counter
        self.confirmed_disabled: bool | None = None
        self.end_syncs = 0  # the SYNCs the end phase sent (`end_phase`)
        self._clear_notes()

    # -- what the boot found missing or left off: one log line each, and the run's record --------
    def _clear_notes(self) -> None:
        self.missing: list[dict] = []  # optional objects a drive does not have: node, object, abort, cost
        self.notes: list[str] = []     # what the master decided for want of them, or left off in lockstep

    def _note_missing(self, node, s: Setting, code: int) -> None:
        self.missing.append({"node": node.id, "object": s.name, "what": s.what, "abort": f"0x{code:08X}",
                             "meaning": ABSENT_ABORTS.get(code, ""), "without": s.without})

    def _log_missing(self) -> None:
        if self.missing:
            log.warning("drives: optional objects not on the drive, not set: %s", "; ".join(
                f"node {m['node']} {m['object']} {m['what']} (abort {m['abort']}, {m['meaning']}): {m['without']}"
                for m in self.missing))

    def setup_record(self) -> dict:
        """What the run's record keeps of the boot: the missing objects, the notes, and how the
        TPDOs are matched to their SYNC."""
        matched = (f"SYNC counter echo 0x{self.profile.echo_index:04X}" if self.profile.stamped
                   else "arrival after the SYNC")
        return {"missing": list(self.missing), "notes": list(self.notes), "tpdo_matched_by": matched}

    # -- notifier on/off: canopen's reception thread runs only during boot and shutdown -------
    def attach(self) -> None:
        self.bus.set_filters(None)
        self.network.notifier = can.Notifier(self.bus, self.network.listeners, 0.05)

    def detach(self) -> None:
        if self.network.notifier is not None:
            self.network.notifier.stop(timeout=1.0)
            self.network.notifier = None

    # -- boot ---------------------------------------------------------------------------------
    def boot(self, boot_timeout: float = 10.0) -> None:
        self.attach()
        self._clear_notes()
        try:
            for node in self.nodes:
                self._reset_and_wait_bootup(node, boot_timeout)
            self.found = self.inspect()
            self.check(self.found)
            self.profile = self._tpdo_profile()
            self._note_lockstep()
            for node in self.nodes:
                self._configure(node)
            self._log_missing()
            self.start_heartbeat()
            for node in self.nodes:
                node.nmt.send_command(cia.NMT_START)  # PDOs run from here
            for node in self.nodes:
                for axis in range(self.axes_per_node):
                    self._enable(node, axis)
        finally:
            self.detach()

    def _reset_and_wait_bootup(self, node, timeout: float) -> None:
        booted = threading.Event()

        def on_heartbeat(cob_id, data, timestamp):
            if len(data) == 1 and data[0] == cia.BOOTUP:
                booted.set()

        self.network.subscribe(cia.heartbeat_id(node.id), on_heartbeat)
        try:
            end = time.monotonic() + timeout
            while not booted.is_set():
                node.nmt.send_command(cia.NMT_RESET_COMMUNICATION)  # the node answers with boot-up
                if booted.wait(min(0.5, max(0.0, end - time.monotonic()))):
                    break
                if time.monotonic() >= end:
                    raise BootError(f"node {node.id}: no boot-up message within {timeout:g} s on "
                                    f"{self.bus.channel_info}; is a drive with node ID {node.id} on this bus?")
        finally:
            self.network.unsubscribe(cia.heartbeat_id(node.id), on_heartbeat)

    def _sdo_write(self, node, index: int, sub: int, fmt: str, value: int, what: str) -> None:
        try:
            node.sdo.download(index, sub, struct.pack("<" + fmt, value))
        except SdoAbortedError as exc:
            raise BootError(f"node {node.id}: SDO write of {what} (0x{index:04X} sub {sub} = {value}) "
                            f"refused: {exc}") from None
        except SdoCommunicationError as exc:
            raise BootError(f"node {node.id}: no SDO answer writing {what} (0x{index:04X}): {exc}") from None

    @overload
    def _sdo_read(self, node, index: int, sub: int, fmt: str, what: str, optional: Literal[False] = False) -> int:
        ...

    @overload
    def _sdo_read(self, node, index: int, sub: int, fmt: str, what: str, optional: bool) -> int | None:
        ...

    def _sdo_read(self, node, index: int, sub: int, fmt: str, what: str, optional: bool = False) -> int | None:
        """An object's value. With `optional`, None where the drive does not have it (one of
        ABSENT_ABORTS)."""
        try:
            data = node.sdo.upload(index, sub)
        except SdoAbortedError as exc:
            if optional and exc.code in ABSENT_ABORTS:
                return None
            raise BootError(f"node {node.id}: SDO read of {what} (0x{index:04X} sub {sub}) refused: {exc}") from None
        except SdoCommunicationError as exc:
            raise BootError(f"node {node.id}: no SDO answer reading {what} (0x{index:04X}): {exc}") from None
        try:
            return struct.unpack("<" + fmt, data)[0]
        except struct.error:
            raise BootError(f"node {node.id}: {what} (0x{index:04X}) answered {len(data)} bytes, "
                            f"expected {struct.calcsize(fmt)}") from None

    # -- what the drives are, against their description ---------------------------------------
    def _axes(self, i: int) -> list[tuple[int, int]]:
        """(local axis on the node, gantry axis) of node i."""
        return [(a, a) for a in range(self.axes_per_node)] if self.axes_per_node == 2 else [(0, i)]

    def inspect(self) -> list[dict]:
        """Read what each drive says it is: 0x1000, and per axis 0x6076, 0x6072, 0x60B2, the
        factor group and 0x6502 (None where the drive has no such object)."""
        out = []
        for i, node in enumerate(self.nodes):
            entry: dict[str, Any] = {"node": node.id,
                                     "device_type": self._sdo_read(node, cia.DEVICE_TYPE, 0, "I", "device type"),
                                     "axes": []}
            for local, axis in self._axes(i):
                want = self.drives.axes[axis]
                objects = {}
                for (index, sub) in [*want.objects(), (0x6502, 0)]:
                    fmt = OBJECT_FORMATS.get(index, "I")
                    objects[(index, sub)] = self._sdo_read(node, cia.axis_index(index, local), sub, fmt,
                                                           OBJECT_NAMES.get(index, f"0x{index:04X}"), optional=True)
                entry["axes"].append({"axis": "xy"[axis], "local": local, "objects": objects})
            out.append(entry)
        return out

    def check(self, found: list[dict]) -> None:
        """Refuse drives that do not match their description: a BootError naming each object and
        both values (before anything is written to the drives)."""
        problems = []
        for entry in found:
            if entry["device_type"] & 0xFFFF != cia.CIA402_DEVICE_TYPE:
                problems.append(f"node {entry['node']}: device type 0x1000 is 0x{entry['device_type']:08X}, "
                                "not a CiA 402 drive")
            for ax in entry["axes"]:
                want = self.drives.axes["xy".index(ax["axis"])]
                read = ax["objects"]
                for index in (0x6076, 0x6072):
                    if read.get((index, 0)) is None:
                        problems.append(f"node {entry['node']} axis {ax['axis']}: the drive has no 0x{index:04X} "
                                        f"({OBJECT_NAMES[index]}); the torque chain needs it")
                modes = read.get((0x6502, 0))
                if modes is None:
                    note = (f"node {entry['node']} axis {ax['axis']}: no 0x6502 supported drive modes; CST is "
                            "checked by 0x6061 (modes of operation display) once set")
                    if note not in self.notes:
                        self.notes.append(note)
                        log.warning("%s", note)
                elif not modes & CST_SUPPORTED_BIT:
                    problems.append(f"node {entry['node']} axis {ax['axis']}: 0x6502 supported drive modes is "
                                    f"0x{modes:08X}, without cyclic synchronous torque (bit 9)")
                problems += [f"node {entry['node']} " + m for m in mismatches(ax["axis"], want, read)]
        if self.period < max(a.min_cycle_s for a in self.drives.axes) - 1e-12:
            problems.append(f"the period {self.period * 1e3:g} ms is below the drives' minimum cycle time "
                            f"{max(a.min_cycle_s for a in self.drives.axes) * 1e3:g} ms")
        if problems:
            raise BootError(f"the drives do not match the description {self.drives.name!r}; nothing was enabled:\n  "
                            + "\n  ".join(problems))

    def monitors(self, i: int) -> list[Setting]:
        """The monitors the description gives node i, to be set where the drive has them."""
        axes = [self.drives.axes[a] for _, a in self._axes(i)]
        out = []
        window = min(a.sync_window_fraction for a in axes)
        if window > 0:
            out.append(Setting(cia.SYNCHRONOUS_WINDOW_LENGTH, 0, "I", int(window * self.period * 1e6),
                               "synchronous window length 0x1007 [µs]",
                               "the drive takes an RPDO whenever it comes", "synchronous window 0x1007"))
        deadline = min(a.rpdo_deadline_cycles for a in axes)
        if deadline > 0:
            ms = max(1, math.ceil(deadline * self.period * 1e3))
            out.append(Setting(cia.RPDO1_COMMUNICATION, 5, "H", ms, "RPDO1 event timer 0x1400:05 (deadline) [ms]",
                               "no RPDO deadline: the drive keeps its last torque until the heartbeat "
                               "or the SYNC loss stops it", "RPDO deadline 0x1400:05"))
        for local, axis in self._axes(i):
            out.append(Setting(cia.axis_index(cia.ABORT_CONNECTION_OPTION, local), 0, "h",
                               self.drives.axes[axis].abort_option, "abort connection option code 0x6007",
                               "the drive reacts to a lost master as its vendor set it"))
        return out

    def protections(self, i: int) -> list[Setting]:
        """The monitors the master sets up on node i. In lockstep the SYNCs are paced by the
        slowest answer, not the clock: the drive's clock-bound monitors stay off (`_note_lockstep`)."""
        return [s for s in self.monitors(i) if not (self.lockstep and s.clock_bound)]

    def _note_lockstep(self) -> None:
        if not self.lockstep:
            return
        off = sorted({s.clock_bound for i in range(len(self.nodes)) for s in self.monitors(i) if s.clock_bound})
        if off:
            note = (f"lockstep: SYNCs are paced by the slowest answer, so the drives' clock-bound monitors "
                    f"stay off: {', '.join(off)}")
            self.notes.append(note)
            log.info("%s", note)

    def _probe_optional(self, node, s: Setting) -> None:
        """Read an object the drive may lack (the dry run writes nothing): absent, noted."""
        try:
            node.sdo.upload(s.index, s.sub)
        except SdoAbortedError as exc:
            if exc.code in ABSENT_ABORTS:
                self._note_missing(node, s, exc.code)
        except SdoCommunicationError as exc:
            raise BootError(f"node {node.id}: no SDO answer reading {s.what} (0x{s.index:04X}): {exc}") from None

    def _write_optional(self, node, s: Setting) -> None:
        """Write an object the drive may lack. Absent (ABSENT_ABORTS): noted, not fatal.
        Read-only (0x06010002): fine if it already holds the value, else fatal. Any other abort
        refuses what the master needs: a BootError naming the object, the value and the abort."""
        try:
            node.sdo.download(s.index, s.sub, struct.pack("<" + s.fmt, s.value))
        except SdoAbortedError as exc:
            if exc.code in ABSENT_ABORTS:
                self._note_missing(node, s, exc.code)
                return
            if exc.code == cia.ABORT_READ_ONLY:
                held = self._sdo_read(node, s.index, s.sub, s.fmt, s.what)
                if held == s.value:
                    return
                raise BootError(f"node {node.id}: {s.what} (0x{s.index:04X} sub {s.sub}) is read-only at {held}, "
                                f"the master needs {s.value}") from None
            raise BootError(f"node {node.id}: SDO write of {s.what} (0x{s.index:04X} sub {s.sub} = {s.value}) "
                            f"refused: {exc}") from None
        except SdoCommunicationError as exc:
            raise BootError(f"node {node.id}: no SDO answer writing {s.what} (0x{s.index:04X}): {exc}") from None

    def _tpdo_profile(self):
        """The TPDO layout for these drives. The SYNC counter echo is mapped only where the drive
        description names one (a manufacturer object means what its vendor says, CiA 301) and
        every drive has it; otherwise TPDOs are matched to their SYNC by arrival."""
        if not self.profile.stamped:
            return self.profile
        echoes = {a.sync_counter_echo for a in self.drives.axes}
        why = None
        if len(echoes) != 1 or 0 in echoes:
            why = f"the drive description {self.drives.name!r} names no SYNC counter echo"
        else:
            echo = echoes.pop()
            wanted = [echo] + ([cia.HIGH_RESOLUTION_TIME_STAMP] if self.profile.fd else [])
            lacking = [(node.id, index) for node in self.nodes for index in wanted
                       if self._sdo_read(node, index, 0, "B" if index == echo else "I",
                                         f"0x{index:04X}", optional=True) is None]
            if lacking:
                why = "no " + ", ".join(f"0x{i:04X} on node {n}" for n, i in lacking)
            else:
                return cs.make_profile(self.profile.name, self.profile.node_ids, stamped=True, echo=echo)
        note = f"TPDOs are matched to their SYNC by arrival: {why}"
        self.notes.append(note)
        log.info("%s", note)
        return cs.make_profile(self.profile.name, self.profile.node_ids, stamped=False)

    def dry_run(self, boot_timeout: float = 10.0) -> dict:
        """Boot the drives (NMT reset, boot-up), read and check them, and say what the master
        would set; nothing is written and nothing enabled. The nodes stay pre-operational."""
        self._clear_notes()
        self.attach()
        try:
            for node in self.nodes:
                self._reset_and_wait_bootup(node, boot_timeout)
            found = self.inspect()
            try:
                self.check(found)
                verdict, match = "the drives match the description", True
            except BootError as exc:
                verdict, match = str(exc), False
            for i, node in enumerate(self.nodes):  # which of what the boot would write each drive has
                for setting in self.optional_settings(i):
                    self._probe_optional(node, setting)
            self._note_lockstep()
        finally:
            self.detach()
        absent = {(m["node"], m["object"]) for m in self.missing}
        plan = {node.id: [f"{s.name} = {s.value} ({s.what})" for s in self.protections(n)
                          if (node.id, s.name) not in absent] for n, node in enumerate(self.nodes)}
        return {"description": self.drives.name, "found": found, "verdict": verdict, "match": match,
                "would_set": plan, "notes": list(self.notes), "missing": list(self.missing),
                "period_us": round(self.period * 1e6)}

    def optional_settings(self, i: int) -> list[Setting]:
        """What the boot writes to node i where the drive has it, in the order it writes them:
        0x1019, 0x60C2:01, 0x60C2:02, 0x1016:01, then the monitors (`protections`)."""
        value, exp = period_exponent(self.period)
        without_cycle = "the drive takes its cycle from 0x1006 alone"
        return [Setting(cia.SYNC_COUNTER_OVERFLOW_VALUE, 0, "B", cs.SYNC_COUNTER_OVERFLOW,
                        "synchronous counter overflow value 0x1019", "the drive reads SYNCs without their counter"),
                Setting(cia.INTERPOLATION_TIME_PERIOD, 1, "B", value, "interpolation time period value 0x60C2:01",
                        without_cycle),
                Setting(cia.INTERPOLATION_TIME_PERIOD, 2, "b", exp, "interpolation time index 0x60C2:02", without_cycle),
                Setting(cia.CONSUMER_HEARTBEAT_TIME, 1, "I", (MASTER_NODE_ID << 16) | self.consumer_timeout_ms,
                        "consumer heartbeat time 0x1016:01", "the drive does not watch the master's heartbeat"),
                *self.protections(i)]

    def _configure(self, node) -> None:
        n = self.axes_per_node
        us = round(self.period * 1e6)
        sync_counter, *cycle, consumer = self.optional_settings(i := self.nodes.index(node))[:4]
        # 0x1019 may only change while 0x1006 is 0 (CiA 301), so it goes first
        self._write_optional(node, sync_counter)
        self._sdo_write(node, cia.COMMUNICATION_CYCLE_PERIOD, 0, "I", us, "communication cycle period [µs]")
        for setting in cycle:
            self._write_optional(node, setting)
        self._write_optional(node, consumer)
        self._sdo_write(node, cia.PRODUCER_HEARTBEAT_TIME, 0, "H", self.heartbeat_ms, "producer heartbeat [ms]")
        for setting in self.protections(i):
            self._write_optional(node, setting)
        self._map_pdo(node, cia.RPDO1_COMMUNICATION, cia.RPDO1_MAPPING, cia.rpdo1_id(node.id),
                      self.profile.rpdo_entries, "RPDO1")
        self._map_pdo(node, cia.TPDO1_COMMUNICATION, cia.TPDO1_MAPPING, cia.tpdo1_id(node.id),
                      self.profile.tpdo_entries, "TPDO1")
        for a in range(n):
            self._sdo_write(node, cia.axis_index(cia.MODES_OF_OPERATION, a), 0, "b", cia.MODE_CST,
                            f"modes of operation ({cia.MODE_CST} = CST)")
            shown = self._sdo_read(node, cia.axis_index(cia.MODES_OF_OPERATION_DISPLAY, a), 0, "b",
                                   "modes of operation display")
            if shown != cia.MODE_CST:
                raise BootError(f"node {node.id} axis {a + 1}: modes of operation display is {shown}, not 10 (CST)")

    def _map_pdo(self, node, comm: int, mapping: int, cob_id: int, entries: list[int], name: str) -> None:
        """CiA 301 order: invalidate the PDO, clear the mapping, write it, set its count, validate."""
        self._sdo_write(node, comm, 1, "I", cob_id | cia.PDO_COB_ID_INVALID, f"{name} COB-ID (invalid)")
        self._sdo_write(node, comm, 2, "B", cia.PDO_SYNCHRONOUS, f"{name} transmission type (synchronous, every SYNC)")
        self._sdo_write(node, mapping, 0, "B", 0, f"{name} mapping count")
        for sub, entry in enumerate(entries, 1):
            self._sdo_write(node, mapping, sub, "I", entry, f"{name} mapping entry {sub}")
        self._sdo_write(node, mapping, 0, "B", len(entries), f"{name} mapping count")
        self._sdo_write(node, comm, 1, "I", cob_id, f"{name} COB-ID")

    def _enable(self, node, axis: int) -> None:
        """Walk the CiA 402 state machine to OPERATION ENABLED (with a fault reset if needed)."""
        cw_index, sw_index = cia.axis_index(cia.CONTROLWORD, axis), cia.axis_index(cia.STATUSWORD, axis)
        where = f"node {node.id} axis {axis + 1}"
        for _ in range(8):
            state = state_of(self._sdo_read(node, sw_index, 0, "H", "statusword"))
            if state == "OPERATION ENABLED":
                return
            if state == "FAULT":
                self._sdo_write(node, cw_index, 0, "H", cia.CONTROLWORD_DISABLE_VOLTAGE, "controlword")
                self._sdo_write(node, cw_index, 0, "H", State402.CW_SWITCH_ON_DISABLED, "controlword (fault reset)")
                continue
            nxt = next((v for k, v in State402.NEXTSTATE2ANY.items() if state == k or state in k), None)
            command = State402.TRANSITIONTABLE.get((state, nxt)) if nxt else None
            if command is None:
                raise BootError(f"{where}: no CiA 402 transition from {state}")
            self._sdo_write(node, cw_index, 0, "H", command, f"controlword ({state} -> {nxt})")
        raise BootError(f"{where}: did not reach OPERATION ENABLED (last state {state})")

    @staticmethod
    def heartbeat_message() -> can.Message:
        return can.Message(arbitration_id=cia.heartbeat_id(MASTER_NODE_ID), data=[cia.OPERATIONAL],
                           is_extended_id=False)

    def start_heartbeat(self) -> None:
        if self._heartbeat_task is None:
            self._heartbeat_task = self.bus.send_periodic(self.heartbeat_message(), self.heartbeat_ms / 1000.0)

    def stop_heartbeat(self) -> None:
        if self._heartbeat_task is not None:
            self._heartbeat_task.stop()
            self._heartbeat_task = None

    # -- shutdown -----------------------------------------------------------------------------
    def end_phase(self, controlword: int, timeout: float | None = None) -> bool:
        """The end of the run, as the loop in C does it: SYNC, then `controlword` (Shutdown, or
        quick stop after a stop) with zero torque right after it, inside the synchronous window
        0x1007 (CiA 301: a synchronous RPDO takes effect at the next SYNC, the last one received
        winning, and one outside the window may be discarded), repeated every cycle until every
        axis's statusword in the TPDOs confirms it (`cia.end_confirmed`): a drive that missed the
        command (a stall, a lost frame) gets it again. Nothing else is sent in between, so the
        command is never overwritten. True once confirmed, False after `timeout`."""
        timeout = CONFIRM_TIMEOUT_S if timeout is None else timeout
        end = time.monotonic() + timeout
        k = self.cycles_done
        want = set(self.profile.tpdo_cob_ids)
        confirmed: dict[int, bool] = {}
        while time.monotonic() < end:
            self.bus.send(self.profile.sync_message(k))
            for cob_id, data in self.profile.encode_rpdo(controlword, 0, 0):
                self.bus.send(self.profile.message(cob_id, data))
            k += 1
            self.end_syncs = k - self.cycles_done
            until = time.monotonic() + max(self.period, 0.002)
            while (left := until - time.monotonic()) > 0:
                msg = self.bus.recv(left)
                if msg is None or msg.arbitration_id not in want:
                    continue
                try:
                    t = self.profile.decode_tpdo(msg.arbitration_id, msg.data)
                except Exception:
                    continue
                words = t.statusword if t.axis is None else (t.statusword,)
                confirmed[msg.arbitration_id] = all(cia.end_confirmed(w, controlword) for w in words)
            if len(confirmed) == len(want) and all(confirmed.values()):
                return True
        return False

    def shutdown(self, verify: bool = True, ended_by_loop: bool = False, end_phase: bool = True) -> None:
        """Disable the drives and stop them. Unless the cyclic loop ended the run so itself
        (`ended_by_loop`): the end phase (`end_phase`) with Shutdown after a normal end (`verify`),
        with quick stop after a stop, so that a quick stop the loop sent is not overwritten. Then,
        after a normal end, an SDO check of every axis: a drive still enabled raises
        DrivesLeftEnabled naming it (after NMT stop). Without `end_phase` (the boot failed: no
        drive is enabled, none answers PDOs) only the NMT stop."""
        problems = []
        if end_phase and not ended_by_loop:
            command = cia.CONTROLWORD_SHUTDOWN if verify else cia.CONTROLWORD_QUICK_STOP
            self.confirmed_disabled = self.end_phase(command)
            if not self.confirmed_disabled:
                what = "READY TO SWITCH ON" if verify else "QUICK STOP ACTIVE"
                problems.append(f"not every drive confirmed {what} within {CONFIRM_TIMEOUT_S:g} s "
                                "(its heartbeat consumer will stop it)")
        still = []
        if verify:
            self.attach()
            try:
                for node in self.nodes:
                    for axis in range(self.axes_per_node):
                        try:
                            sw = self._sdo_read(node, cia.axis_index(cia.STATUSWORD, axis), 0, "H", "statusword")
                        except BootError as exc:
                            problems.append(f"node {node.id}: {exc}")
                            continue
                        if state_of(sw) == "OPERATION ENABLED":
                            still.append(f"node {node.id} axis {axis + 1}")
            finally:
                self.detach()
        for node in self.nodes:
            # canopen types a node's id as optional; each of ours was made with one
            stop = bytes([cia.NMT_STOP, node.id])  # type: ignore[list-item]
            self.bus.send(can.Message(arbitration_id=cia.NMT, data=stop, is_extended_id=False))
        self.stop_heartbeat()
        if problems:
            log.warning("shutdown: %s", "; ".join(problems))
        if still:
            raise DrivesLeftEnabled(f"{', '.join(still)} still OPERATION ENABLED after the Shutdown; NMT stop sent "
                                    "(the drive's 0x6007 reaction stops it)")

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
            return int(round(value)), exp
    raise ConfigError(f"period {period_s} s has no exact 0x60C2 representation")


def state_of(statusword: int) -> str:
    for name, (mask, value) in State402.SW_MASK.items():
        if statusword & mask == value:
            return name
    return f"UNKNOWN (0x{statusword:04X})"


CONFIRM_TIMEOUT_S = 0.5
# the objects the master reads at boot: their CiA 402 data types (struct formats) and names
OBJECT_FORMATS = {0x6076: "I", 0x6072: "H", 0x60B2: "h", 0x608F: "I", 0x6091: "I", 0x6092: "I", 0x6502: "I"}
OBJECT_NAMES = {0x6076: "rated torque", 0x6072: "max torque", 0x60B2: "torque offset",
                0x608F: "position encoder resolution", 0x6091: "gear ratio", 0x6092: "feed constant",
                0x6502: "supported drive modes"}  # after a fault, how long the master repeats Shutdown until the drives confirm

class DriveMaster:
    """The canopen side of the controller: one RemoteNode per drive node, SDO only."""

    def __init__(self, bus: can.BusABC, profile, period: float,
                 heartbeat_ms: int = 100, consumer_timeout_ms: int = 1000, sdo_timeout: float = 0.5,
                 drives: DriveDescription | None = None):
        self.bus = bus
        self.drives = drives or PRESETS["bench"]
        self.profile = profile
        self.period = period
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
        self._heartbeat_task = None
        self.cycles_done = 0  # set by the cyclic path: the shutdown SYNC carries the next counter
        self.confirmed_disabled: bool | None = None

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
        try:
            for node in self.nodes:
                self._reset_and_wait_bootup(node, boot_timeout)
            self.found = self.inspect()
            self.check(self.found)
            missing = [node.id for node in self.nodes if self.profile.stamped and not self._drive_stamps(node)]
            if missing:
                # drives without them: TPDOs are matched to their SYNC by receive time, and the law
                # takes the SYNC's send time as the sample time
                log.info("node(s) %s have no SYNC counter echo (0x%04X)%s: TPDOs are matched to their "
                         "SYNC by receive time", missing, cia.SYNC_COUNTER_ECHO,
                         f" or time stamp (0x{cia.HIGH_RESOLUTION_TIME_STAMP:04X})" if self.profile.fd else "")
                self.profile = cs.make_profile(self.profile.name, self.profile.node_ids, stamped=False)
            for node in self.nodes:
                self._configure(node)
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

    def _sdo_read(self, node, index: int, sub: int, fmt: str, what: str, optional: bool = False) -> int | None:
        """An object's value. With `optional`, None where the drive does not have it (SDO abort
        0x0602xxxx / 0x0609001x: no such object or sub-index)."""
        try:
            data = node.sdo.upload(index, sub)
        except SdoAbortedError as exc:
            if optional and exc.code >> 16 in (0x0602, 0x0609) and exc.code & 0xFFF0 in (0x0000, 0x0010):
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
            entry = {"node": node.id, "device_type": self._sdo_read(node, cia.DEVICE_TYPE, 0, "I", "device type"),
                     "axes": []}
            for local, axis in self._axes(i):
                want = self.drives.axes[axis]
                objects = {}
                for (index, sub) in list(want.objects()) + [(0x6502, 0)]:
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
                if modes is not None and not modes & CST_SUPPORTED_BIT:
                    problems.append(f"node {entry['node']} axis {ax['axis']}: 0x6502 supported drive modes is "
                                    f"0x{modes:08X}, without cyclic synchronous torque (bit 9)")
                problems += [f"node {entry['node']} " + m for m in mismatches(ax["axis"], want, read)]
        if self.period < max(a.min_cycle_s for a in self.drives.axes) - 1e-12:
            problems.append(f"the period {self.period * 1e3:g} ms is below the drives' minimum cycle time "
                            f"{max(a.min_cycle_s for a in self.drives.axes) * 1e3:g} ms")
        if problems:
            raise BootError(f"the drives do not match the description {self.drives.name!r}; nothing was enabled:\n  "
                            + "\n  ".join(problems))

    def protections(self, i: int) -> list[tuple[int, int, str, int, str]]:
        """What the master sets up on node i where the drive has it: (index, sub, format, value,
        what). The heartbeat consumer is written in any case (_configure)."""
        axes = [self.drives.axes[a] for _, a in self._axes(i)]
        out = []
        window = min(a.sync_window_fraction for a in axes)
        if window > 0:
            out.append((cia.SYNCHRONOUS_WINDOW_LENGTH, 0, "I", int(window * self.period * 1e6),
                        "synchronous window length 0x1007 [µs]"))
        deadline = min(a.rpdo_deadline_cycles for a in axes)
        if deadline > 0:
            ms = max(1, math.ceil(deadline * self.period * 1e3))
            out.append((cia.RPDO1_COMMUNICATION, 5, "H", ms, "RPDO1 event timer 0x1400:05 (deadline) [ms]"))
        for local, axis in self._axes(i):
            out.append((cia.axis_index(cia.ABORT_CONNECTION_OPTION, local), 0, "h", self.drives.axes[axis].abort_option,
                        "abort connection option code 0x6007"))
        return out

    def _protect(self, i: int, node) -> list[str]:
        """Write the protections; one that the drive does not have is noted, not fatal."""
        notes = []
        for index, sub, fmt, value, what in self.protections(i):
            try:
                node.sdo.download(index, sub, struct.pack("<" + fmt, value))
            except SdoAbortedError as exc:
                if exc.code >> 16 == 0x0602:
                    notes.append(f"node {node.id}: no {what} on this drive; not set")
                    continue
                raise BootError(f"node {node.id}: SDO write of {what} (0x{index:04X} sub {sub} = {value}) "
                                f"refused: {exc}") from None
            except SdoCommunicationError as exc:
                raise BootError(f"node {node.id}: no SDO answer writing {what} (0x{index:04X}): {exc}") from None
        for note in notes:
            log.warning("%s", note)
        return notes

    def dry_run(self, boot_timeout: float = 10.0) -> dict:
        """Boot the drives (NMT reset, boot-up), read and check them, and say what the master
        would set; nothing is written and nothing enabled. The nodes stay pre-operational."""
        self.attach()
        try:
            for node in self.nodes:
                self._reset_and_wait_bootup(node, boot_timeout)
            found = self.inspect()
            try:
                self.check(found)
                verdict = "the drives match the description"
            except BootError as exc:
                verdict = str(exc)
        finally:
            self.detach()
        plan = {node.id: [f"0x{i:04X}:{s:02X} = {v} ({w})" for i, s, _, v, w in self.protections(n)]
                for n, node in enumerate(self.nodes)}
        return {"description": self.drives.name, "found": found, "verdict": verdict, "would_set": plan,
                "period_us": int(round(self.period * 1e6))}

    def _configure(self, node) -> None:
        n = self.axes_per_node
        us = int(round(self.period * 1e6))
        # 0x1019 may only change while 0x1006 is 0 (CiA 301), so it goes first
        self._sdo_write(node, cia.SYNC_COUNTER_OVERFLOW_VALUE, 0, "B", cs.SYNC_COUNTER_OVERFLOW, "synchronous counter overflow value")
        self._sdo_write(node, cia.COMMUNICATION_CYCLE_PERIOD, 0, "I", us, "communication cycle period [µs]")
        value, exp = period_exponent(self.period)
        self._sdo_write(node, cia.INTERPOLATION_TIME_PERIOD, 1, "B", value, "interpolation time period value")
        self._sdo_write(node, cia.INTERPOLATION_TIME_PERIOD, 2, "b", exp, "interpolation time index")
        self._sdo_write(node, cia.CONSUMER_HEARTBEAT_TIME, 1, "I", (MASTER_NODE_ID << 16) | self.consumer_timeout_ms, "consumer heartbeat")
        self._sdo_write(node, cia.PRODUCER_HEARTBEAT_TIME, 0, "H", self.heartbeat_ms, "producer heartbeat [ms]")
        self._protect(self.nodes.index(node), node)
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

    def _drive_stamps(self, node) -> bool:
        """Whether the drive has the objects a stamped TPDO maps (an SDO read of each)."""
        wanted = [cia.SYNC_COUNTER_ECHO] + ([cia.HIGH_RESOLUTION_TIME_STAMP] if self.profile.fd else [])
        for index in wanted:
            try:
                node.sdo.upload(index, 0)
            except SdoAbortedError:
                return False
            except SdoCommunicationError as exc:
                raise BootError(f"node {node.id}: no SDO answer reading 0x{index:04X}: {exc}") from None
        return True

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
    def _confirm_disabled(self, timeout: float = None) -> bool:
        """Keep cycling (Shutdown with zero torque, then SYNC) until every axis's statusword in
        the TPDOs says it left OPERATION ENABLED, as a master does after a fault: a drive that
        missed the first command (a stalled drive, a lost frame) gets it again."""
        timeout = CONFIRM_TIMEOUT_S if timeout is None else timeout
        end = time.monotonic() + timeout
        k = self.cycles_done + 1
        want = set(self.profile.tpdo_cob_ids)
        enabled: dict[int, bool] = {}
        while time.monotonic() < end:
            for cob_id, data in self.profile.encode_rpdo(cia.CONTROLWORD_SHUTDOWN, 0, 0):
                self.bus.send(self.profile.message(cob_id, data))
            self.bus.send(self.profile.sync_message(k))
            k += 1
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
                enabled[msg.arbitration_id] = any(state_of(w) == "OPERATION ENABLED" for w in words)
            if len(enabled) == len(want) and not any(enabled.values()):
                return True
        return False

    def shutdown(self, verify: bool = True, confirm: bool | None = None, ended_by_loop: bool = False) -> None:
        """Disable the drives and stop them: RPDO controlword Shutdown with zero torque, one SYNC so
        a synchronous RPDO takes effect (unless the cyclic loop ended the run so itself,
        `ended_by_loop`), then (normal exit) an SDO check, then NMT stop."""
        if not ended_by_loop:
            for cob_id, data in self.profile.encode_rpdo(cia.CONTROLWORD_SHUTDOWN, 0, 0):
                self.bus.send(self.profile.message(cob_id, data))
            self.bus.send(self.profile.sync_message(self.cycles_done))
        problems = []
        if confirm if confirm is not None else not verify:  # after a fault: the drives' TPDOs must say so
            self.confirmed_disabled = self._confirm_disabled()
            if not self.confirmed_disabled:
                problems.append(f"no drive confirmed it left OPERATION ENABLED within {CONFIRM_TIMEOUT_S:g} s "
                                "(its heartbeat consumer will fault it)")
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
                            problems.append(f"node {node.id} axis {axis + 1} still enabled")
            finally:
                self.detach()
        for node in self.nodes:
            self.bus.send(can.Message(arbitration_id=cia.NMT, data=bytes([cia.NMT_STOP, node.id]),
                                      is_extended_id=False))
        self.stop_heartbeat()
        if problems:
            log.warning("shutdown: %s", "; ".join(problems))

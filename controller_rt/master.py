"""Boot and shutdown of the drives, with the `canopen` package: NMT, SDO configuration and the
CiA 402 state machine up to Operation Enabled. Only standard CiA 301/402 objects are used, so a
real CiA 402 drive boots the same way. The cyclic path (cyclic.py) does not use canopen.
"""
from __future__ import annotations

import logging
import struct
import threading
import time

import can
import canopen
from canopen.profiles.p402 import State402
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from hil import canopen_schedule as cs

log = logging.getLogger("hil.controller")

MASTER_NODE_ID = 0x7F  # the master's own heartbeat is 0x77F
AXIS_OFFSET = 0x800    # CiA 402: the second axis of a device at +0x800
CIA402_DEVICE_TYPE = 0x192


class BootError(RuntimeError):
    """The drives could not be brought to Operation Enabled; the message says which node and why."""


def period_exponent(period_s: float) -> tuple[int, int]:
    """0x60C2 interpolation time period: value (U8) and exponent (I8) with value * 10^exp = period."""
    for exp in range(-6, 1):
        value = period_s / 10.0 ** exp
        if value <= 255 and abs(value - round(value)) < 1e-9 * max(1.0, value):
            return int(round(value)), exp
    raise ValueError(f"period {period_s} s has no exact 0x60C2 representation")


def state_of(statusword: int) -> str:
    for name, (mask, value) in State402.SW_MASK.items():
        if statusword & mask == value:
            return name
    return f"UNKNOWN (0x{statusword:04X})"


def _mapping(index: int, bits: int) -> int:
    return (index << 16) | bits


class DriveMaster:
    """The canopen side of the controller: one RemoteNode per drive node, SDO only."""

    def __init__(self, bus: can.BusABC, profile, period: float,
                 heartbeat_ms: int = 100, consumer_timeout_ms: int = 1000, sdo_timeout: float = 0.5):
        self.bus = bus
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
            for node in self.nodes:
                self._configure(node)
            self._start_heartbeat()
            for node in self.nodes:
                node.nmt.send_command(0x01)  # NMT start: PDOs run from here
            for node in self.nodes:
                for axis in range(self.axes_per_node):
                    self._enable(node, axis)
        finally:
            self.detach()

    def _reset_and_wait_bootup(self, node, timeout: float) -> None:
        booted = threading.Event()

        def on_heartbeat(cob_id, data, timestamp):
            if len(data) == 1 and data[0] == 0x00:
                booted.set()

        self.network.subscribe(0x700 + node.id, on_heartbeat)
        try:
            end = time.monotonic() + timeout
            while not booted.is_set():
                node.nmt.send_command(0x82)  # reset communication: the node answers with boot-up
                if booted.wait(min(0.5, max(0.0, end - time.monotonic()))):
                    break
                if time.monotonic() >= end:
                    raise BootError(f"node {node.id}: no boot-up message within {timeout:g} s on "
                                    f"{self.bus.channel_info}; is a drive with node ID {node.id} on this bus?")
        finally:
            self.network.unsubscribe(0x700 + node.id, on_heartbeat)

    def _sdo_write(self, node, index: int, sub: int, fmt: str, value: int, what: str) -> None:
        try:
            node.sdo.download(index, sub, struct.pack("<" + fmt, value))
        except SdoAbortedError as exc:
            raise BootError(f"node {node.id}: SDO write of {what} (0x{index:04X} sub {sub} = {value}) "
                            f"refused: {exc}") from None
        except SdoCommunicationError as exc:
            raise BootError(f"node {node.id}: no SDO answer writing {what} (0x{index:04X}): {exc}") from None

    def _sdo_read(self, node, index: int, sub: int, fmt: str, what: str) -> int:
        try:
            data = node.sdo.upload(index, sub)
        except SdoAbortedError as exc:
            raise BootError(f"node {node.id}: SDO read of {what} (0x{index:04X} sub {sub}) refused: {exc}") from None
        except SdoCommunicationError as exc:
            raise BootError(f"node {node.id}: no SDO answer reading {what} (0x{index:04X}): {exc}") from None
        try:
            return struct.unpack("<" + fmt, data)[0]
        except struct.error:
            raise BootError(f"node {node.id}: {what} (0x{index:04X}) answered {len(data)} bytes, "
                            f"expected {struct.calcsize(fmt)}") from None

    def _configure(self, node) -> None:
        n = self.axes_per_node
        device_type = self._sdo_read(node, 0x1000, 0, "I", "device type")
        if device_type & 0xFFFF != CIA402_DEVICE_TYPE:
            raise BootError(f"node {node.id}: device type 0x{device_type:08X} is not a CiA 402 drive")
        us = int(round(self.period * 1e6))
        # 0x1019 may only change while 0x1006 is 0 (CiA 301), so it goes first
        self._sdo_write(node, 0x1019, 0, "B", cs.SYNC_COUNTER_OVERFLOW, "synchronous counter overflow value")
        self._sdo_write(node, 0x1006, 0, "I", us, "communication cycle period [µs]")
        value, exp = period_exponent(self.period)
        self._sdo_write(node, 0x60C2, 1, "B", value, "interpolation time period value")
        self._sdo_write(node, 0x60C2, 2, "b", exp, "interpolation time index")
        self._sdo_write(node, 0x1016, 1, "I", (MASTER_NODE_ID << 16) | self.consumer_timeout_ms, "consumer heartbeat")
        self._sdo_write(node, 0x1017, 0, "H", self.heartbeat_ms, "producer heartbeat [ms]")
        rpdo = []
        tpdo = []
        for a in range(n):
            rpdo += [_mapping(0x6040 + AXIS_OFFSET * a, 16), _mapping(0x6071 + AXIS_OFFSET * a, 16)]
            tpdo += [_mapping(0x6041 + AXIS_OFFSET * a, 16), _mapping(0x6064 + AXIS_OFFSET * a, 32)]
        self._map_pdo(node, 0x1400, 0x1600, cs.rpdo1_id(node.id), rpdo, "RPDO1")
        self._map_pdo(node, 0x1800, 0x1A00, cs.tpdo1_id(node.id), tpdo, "TPDO1")
        for a in range(n):
            self._sdo_write(node, 0x6060 + AXIS_OFFSET * a, 0, "b", 10, "modes of operation (10 = CST)")
            shown = self._sdo_read(node, 0x6061 + AXIS_OFFSET * a, 0, "b", "modes of operation display")
            if shown != 10:
                raise BootError(f"node {node.id} axis {a + 1}: modes of operation display is {shown}, not 10 (CST)")

    def _map_pdo(self, node, comm: int, mapping: int, cob_id: int, entries: list[int], name: str) -> None:
        """CiA 301 order: invalidate the PDO, clear the mapping, write it, set its count, validate."""
        self._sdo_write(node, comm, 1, "I", cob_id | 0x80000000, f"{name} COB-ID (invalid)")
        self._sdo_write(node, comm, 2, "B", 1, f"{name} transmission type (synchronous, every SYNC)")
        self._sdo_write(node, mapping, 0, "B", 0, f"{name} mapping count")
        for sub, entry in enumerate(entries, 1):
            self._sdo_write(node, mapping, sub, "I", entry, f"{name} mapping entry {sub}")
        self._sdo_write(node, mapping, 0, "B", len(entries), f"{name} mapping count")
        self._sdo_write(node, comm, 1, "I", cob_id, f"{name} COB-ID")

    def _enable(self, node, axis: int) -> None:
        """Walk the CiA 402 state machine to OPERATION ENABLED (with a fault reset if needed)."""
        cw_index, sw_index = 0x6040 + AXIS_OFFSET * axis, 0x6041 + AXIS_OFFSET * axis
        where = f"node {node.id} axis {axis + 1}"
        for _ in range(8):
            state = state_of(self._sdo_read(node, sw_index, 0, "H", "statusword"))
            if state == "OPERATION ENABLED":
                return
            if state == "FAULT":
                self._sdo_write(node, cw_index, 0, "H", 0x00, "controlword")
                self._sdo_write(node, cw_index, 0, "H", State402.CW_SWITCH_ON_DISABLED, "controlword (fault reset)")
                continue
            nxt = next((v for k, v in State402.NEXTSTATE2ANY.items() if state == k or state in k), None)
            command = State402.TRANSITIONTABLE.get((state, nxt)) if nxt else None
            if command is None:
                raise BootError(f"{where}: no CiA 402 transition from {state}")
            self._sdo_write(node, cw_index, 0, "H", command, f"controlword ({state} -> {nxt})")
        raise BootError(f"{where}: did not reach OPERATION ENABLED (last state {state})")

    def _start_heartbeat(self) -> None:
        msg = can.Message(arbitration_id=0x700 + MASTER_NODE_ID, data=[0x05], is_extended_id=False)
        self._heartbeat_task = self.bus.send_periodic(msg, self.heartbeat_ms / 1000.0)

    # -- shutdown -----------------------------------------------------------------------------
    def shutdown(self, verify: bool = True) -> None:
        """Disable the drives and stop them: RPDO controlword Shutdown with zero torque, one SYNC so
        a synchronous RPDO takes effect, then (normal exit) an SDO check, then NMT stop."""
        for cob_id, data in self.profile.encode_rpdo(State402.CW_SHUTDOWN, 0, 0):
            self.bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False,
                                      is_fd=len(data) > 8, bitrate_switch=len(data) > 8))
        fd = isinstance(self.profile, cs.FdProfile)
        self.bus.send(can.Message(arbitration_id=cs.SYNC, data=bytes([cs.sync_counter(self.cycles_done)]),
                                  is_extended_id=False, is_fd=fd, bitrate_switch=fd))
        problems = []
        if verify:
            self.attach()
            try:
                for node in self.nodes:
                    for axis in range(self.axes_per_node):
                        try:
                            sw = self._sdo_read(node, 0x6041 + AXIS_OFFSET * axis, 0, "H", "statusword")
                        except BootError as exc:
                            problems.append(f"node {node.id}: {exc}")
                            continue
                        if state_of(sw) == "OPERATION ENABLED":
                            problems.append(f"node {node.id} axis {axis + 1} still enabled")
            finally:
                self.detach()
        for node in self.nodes:
            self.bus.send(can.Message(arbitration_id=cs.NMT, data=bytes([0x02, node.id]), is_extended_id=False))
        if self._heartbeat_task is not None:
            self._heartbeat_task.stop()
            self._heartbeat_task = None
        if problems:
            log.warning("shutdown: %s", "; ".join(problems))

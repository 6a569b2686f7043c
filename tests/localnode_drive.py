"""A strict CiA 402 servo drive on `canopen.LocalNode`, written from CiA 301 / CiA 402 alone (it
shares nothing with plant_fmu), to test the bench's master against a drive it was not written with.

One node, one axis, classical CAN. canopen gives the SDO server and the NMT state; this module
builds the object dictionary in code and adds what a drive does on top:

- NMT: reset node / reset communication -> boot-up message 0x700+id [0] -> pre-operational;
  start -> operational; PDOs are received and sent in operational only. The communication
  objects go back to their defaults on a reset. Heartbeat producer (0x1017): canopen's.
- CiA 402 state machine, driven by controlword 0x6040 writes over SDO (at once) and by the
  RPDO's controlword (at the next SYNC). Abort connection option 0x6007 on NMT stop and on a reset
  while Operation Enabled.
- Synchronous PDOs as a strict drive runs them: an RPDO received between two SYNCs is latched,
  the last one winning, and takes effect at the next SYNC; one received more than 0x1007 µs
  after the SYNC that opened its window (0x1007 > 0), or with no window open, is discarded. On
  each SYNC the drive applies the latched RPDO, samples statusword and position, sends its TPDO
  (built from its 0x1A00 mapping as written), and steps its plant over the next 0x1006 µs.
- Plant: a 10 kg mass per axis, x'' = F / m, F = (0x6071 + 0x60B2) ‰ x rated force / 1000
  (0x6071 clamped to ±0x6072); 0x6064 = x in the description's position unit.
- Monitors, each answered by 0x6007 while Operation Enabled and reported once per episode by an
  EMCY (0x80 + id: the code, 0x1001, five zero bytes): the heartbeat consumer 0x1016:01 (armed by
  the producer's first heartbeat, CiA 301; EMCY 0x8130) and the RPDO deadline 0x1400:05 (the
  event timer of a synchronous RPDO as a deadline, armed by the first RPDO; EMCY 0x8250). A
  thread of its own checks them every half millisecond, and ends a quick stop's ramp by the
  drive's own clock once SYNCs have stopped.

`absent` removes objects (an index, or (index, sub)); `refuse` makes an SDO write of an object
abort with a given code; `vendor_2100` adds a manufacturer object 0x2100 that is NOT a SYNC
counter echo (a U8 temperature, read-only, not mappable); `absent_abort` makes the drive answer
a missing object with a code of its own (a non-standard drive).
"""
from __future__ import annotations

import math
import struct
import threading
import time

import can
import canopen
from canopen import objectdictionary as od
from canopen.sdo import SdoAbortedError

# CiA 301 emergency error codes
EMCY_HEARTBEAT = 0x8130
EMCY_RPDO_TIMEOUT = 0x8250
MONITOR_S = 0.0005

# CiA 301 SDO abort codes (table of SDO abort codes)
NO_OBJECT = 0x06020000
NO_SUBINDEX = 0x06090011
NOT_MAPPABLE = 0x06040041
PDO_TOO_LONG = 0x06040042
PARAM_INCOMPATIBLE = 0x06040043
VALUE_RANGE = 0x06090030
VALUE_TOO_LOW = 0x06090032
DEVICE_STATE = 0x08000022

# CiA 402 states and the statusword (0x6041) of each (bits 0-3, 5, 6)
NOT_READY = "NOT READY TO SWITCH ON"
SOD = "SWITCH ON DISABLED"
READY = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OE = "OPERATION ENABLED"
QSA = "QUICK STOP ACTIVE"
FRA = "FAULT REACTION ACTIVE"
FAULT = "FAULT"
_SW = {NOT_READY: 0x0000, SOD: 0x0040, READY: 0x0021, SWITCHED_ON: 0x0023, OE: 0x0027, QSA: 0x0007,
       FRA: 0x000F, FAULT: 0x0008}
SW_VOLTAGE_ENABLED, SW_REMOTE, SW_FOLLOWS = 1 << 4, 1 << 9, 1 << 12

MODE_CST = 10
MASS_KG = 10.0

U8, I8, U16, I16, U32, I32 = (od.UNSIGNED8, od.INTEGER8, od.UNSIGNED16, od.INTEGER16, od.UNSIGNED32,
                              od.INTEGER32)
_FMT = {U8: "<B", I8: "<b", U16: "<H", I16: "<h", U32: "<I", I32: "<i"}

RPDO_MAPPABLE = {0x6040, 0x6071}            # receive: controlword, target torque
TPDO_MAPPABLE = {0x6041, 0x6064, 0x6061}    # transmit: statusword, position actual, mode display


def _var(name, index, sub, dtype, default, access="rw", mappable=False):
    v = od.ODVariable(name, index, sub)
    v.data_type, v.default, v.access_type, v.pdo_mappable = dtype, default, access, mappable
    return v


def build_dictionary(node_id: int, axis, absent=(), vendor_2100: bool = False) -> od.ObjectDictionary:
    """The drive's object dictionary, with the values of the AxisDrive `axis`."""
    absent = set(absent)

    def gone(index, sub=None):
        return index in absent or (sub is not None and (index, sub) in absent)

    d = od.ObjectDictionary()

    def variable(name, index, dtype, default, access="rw", mappable=False):
        if not gone(index, 0):
            d.add_object(_var(name, index, 0, dtype, default, access, mappable))

    def group(cls, name, index, members, highest=None):
        if gone(index):
            return
        g = cls(name, index)
        present = [m for m in members if not gone(index, m[0])]
        top = highest if highest is not None else max([s for s, *_ in present] or [0])
        if not gone(index, 0):
            g.add_member(_var("highest sub-index supported", index, 0, U8, top, "const"))
        for sub, mname, dtype, default, *access in present:
            g.add_member(_var(mname, index, sub, dtype, default, access[0] if access else "rw"))
        d.add_object(g)

    fg = axis.factor_group
    fgv = fg.objects() if fg is not None else {}
    variable("device type", 0x1000, U32, 0x00020192, "ro")
    variable("error register", 0x1001, U8, 0, "ro")
    variable("COB-ID SYNC", 0x1005, U32, 0x80)
    variable("communication cycle period", 0x1006, U32, 0)
    variable("synchronous window length", 0x1007, U32, 0)
    group(od.ODArray, "consumer heartbeat time", 0x1016, [(1, "consumer heartbeat time 1", U32, 0)])
    variable("producer heartbeat time", 0x1017, U16, 0)
    variable("synchronous counter overflow value", 0x1019, U8, 0)
    group(od.ODRecord, "RPDO1 communication parameter", 0x1400,
          [(1, "COB-ID", U32, 0x200 + node_id), (2, "transmission type", U8, 255), (5, "event timer", U16, 0)])
    group(od.ODRecord, "RPDO1 mapping parameter", 0x1600,
          [(0, "number of mapped objects", U8, 1)] + [(s, f"mapped object {s}", U32, 0x60400010 if s == 1 else 0)
                                                      for s in range(1, 9)])
    group(od.ODRecord, "TPDO1 communication parameter", 0x1800,
          [(1, "COB-ID", U32, 0x40000180 + node_id), (2, "transmission type", U8, 255),
           (3, "inhibit time", U16, 0), (5, "event timer", U16, 0)])
    group(od.ODRecord, "TPDO1 mapping parameter", 0x1A00,
          [(0, "number of mapped objects", U8, 1)] + [(s, f"mapped object {s}", U32, 0x60410010 if s == 1 else 0)
                                                      for s in range(1, 9)])
    if vendor_2100:
        variable("drive temperature [°C] (manufacturer-specific)", 0x2100, U8, 35, "ro")
    variable("abort connection option code", 0x6007, I16, 1)
    variable("error code", 0x603F, U16, 0, "ro")
    variable("controlword", 0x6040, U16, 0, "rw", True)
    variable("statusword", 0x6041, U16, 0, "ro", True)
    variable("modes of operation", 0x6060, I8, 0)
    variable("modes of operation display", 0x6061, I8, 0, "ro", True)
    variable("position actual value", 0x6064, I32, 0, "ro", True)
    variable("target torque", 0x6071, I16, 0, "rw", True)
    variable("max torque", 0x6072, U16, axis.max_torque_permille)
    variable("motor rated torque", 0x6076, U32, axis.rated_force_mN)
    variable("torque offset", 0x60B2, I16, axis.torque_offset_permille)
    for index, name, (n1, n2) in ((0x608F, "position encoder resolution", ("encoder increments", "motor revolutions")),
                                  (0x6091, "gear ratio", ("motor revolutions", "shaft revolutions")),
                                  (0x6092, "feed constant", ("feed", "shaft revolutions"))):
        if fg is not None:
            group(od.ODRecord, name, index, [(1, n1, U32, fgv[(index, 1)]), (2, n2, U32, fgv[(index, 2)])])
    group(od.ODRecord, "interpolation time period", 0x60C2,
          [(1, "interpolation time period value", U8, 1), (2, "interpolation time index", I8, -3)])
    variable("supported drive modes", 0x6502, U32, 1 << (MODE_CST - 1), "ro")
    return d


class _StrictLocalNode(canopen.LocalNode):
    """canopen's LocalNode, but an ODArray's sub-indices are only those it has: canopen's ODArray
    makes up any sub-index 1..255 from its sub 1, so its SDO server would accept 0x1016:05."""

    def __init__(self, node_id, dictionary, absent_abort=None):
        super().__init__(node_id, dictionary)
        self.absent_abort = absent_abort

    def _find_object(self, index, subindex):
        if index not in self.object_dictionary:
            raise SdoAbortedError(self.absent_abort or NO_OBJECT)
        obj = self.object_dictionary[index]
        if not isinstance(obj, od.ODVariable):
            if subindex not in obj.subindices:
                raise SdoAbortedError(self.absent_abort or NO_SUBINDEX)
            return obj.subindices[subindex]
        if subindex != 0:
            raise SdoAbortedError(self.absent_abort or NO_SUBINDEX)
        return obj

    def find(self, index, subindex):
        """The object's variable, or SdoAbortedError with the drive's abort code."""
        return self._find_object(index, subindex)


class LocalNodeDrive:
    """One CiA 402 drive node (one axis) on a python-can `virtual` channel.

    `history` holds every state change as (cause, from, to); `events` the PDO events (discarded
    RPDOs and why, overwritten latches, length errors); `errors` exceptions raised in the drive's
    handlers (a test asserts it stays empty)."""

    def __init__(self, node_id: int, axis, channel: str, absent=(), refuse=None, vendor_2100: bool = False,
                 absent_abort: int | None = None, mass_kg: float = MASS_KG):
        self.id = node_id
        self.axis = axis
        self.refuse = dict(refuse or {})
        self.mass = mass_kg
        self.lock = threading.RLock()
        self.dictionary = build_dictionary(node_id, axis, absent, vendor_2100)
        self.node = _StrictLocalNode(node_id, self.dictionary, absent_abort)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.network = canopen.Network(self.bus)
        self.network.add_node(self.node)
        # NMT: canopen's slave changes its state on a command but sends no boot-up on a received
        # reset; this drive handles the command itself (with canopen's state and heartbeat)
        self.network.unsubscribe(0, self.node.nmt.on_command)
        self.network.subscribe(0, self._on_nmt)
        self.network.subscribe(0x80, self._guard(self._on_sync))
        self._on_rpdo_cb = self._guard(self._on_rpdo)
        self._rpdo_cob = None
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        self.history: list[tuple[str, str, str]] = []
        self.events: list[tuple] = []
        self.errors: list[str] = []
        self.syncs = 0
        self.tpdos_sent = 0
        self.rpdos_applied = 0
        self.emcys: list[int] = []
        self._heartbeat_cob = None
        self._power_on()
        self._communication_defaults()
        self.network.notifier = can.Notifier(self.bus, self.network.listeners, 0.05)
        self._closed = False
        self._monitor_stop = threading.Event()
        self._monitor = threading.Thread(target=self._guard(self._watch), name=f"drive-{node_id}-monitors",
                                         daemon=True)
        self._monitor.start()
        # power on: INITIALISING -> boot-up -> PRE-OPERATIONAL
        self._boot()

    # -- life cycle -------------------------------------------------------------------------------
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._monitor_stop.set()
        self._monitor.join(2.0)
        try:
            self.node.nmt.stop_heartbeat()
        finally:
            try:
                if self.network.notifier is not None:
                    self.network.notifier.stop(2.0)
            finally:
                self.bus.shutdown()

    def _guard(self, fn):
        def call(*args):
            try:
                fn(*args)
            except Exception as exc:  # canopen's listener would only log it
                self.errors.append(f"{fn.__name__}: {exc!r}")
        return call

    def _power_on(self) -> None:
        """The application's state (reset application): the state machine, the plant."""
        self.state = SOD  # NOT READY TO SWITCH ON -> SWITCH ON DISABLED automatically (transition 1)
        self.x = self.v = 0.0
        self.error_code = 0
        self.mode = 0
        self._fault_reset_bit = False
        self.node.data_store.clear()

    def _communication_defaults(self) -> None:
        """Reset communication: 0x1000..0x1FFF back to their defaults, no SYNC window open."""
        for index in [i for i in self.node.data_store if 0x1000 <= i <= 0x1FFF]:
            del self.node.data_store[index]
        self.node.nmt.stop_heartbeat()
        self._last_sync_ts = None
        self._sync_mono: float | None = None
        self._latched = None
        self._tpdo_syncs = 0
        self._subscribe_rpdo()
        self._subscribe_heartbeat(0)
        self._clear_monitors()

    # -- monitors: heartbeat consumer 0x1016:01, RPDO deadline 0x1400:05 -----------------------------
    def _clear_monitors(self) -> None:
        self._heartbeat_at = None  # monotonic s of the producer's last heartbeat; None: not armed
        self._rpdo_at = None       # monotonic s of the last RPDO taken; None: not armed
        self._heartbeat_lost = self._rpdo_lost = False

    def _subscribe_heartbeat(self, consumer: int) -> None:
        """0x1016:01 = producer node ID << 16 | time [ms]: listen to that producer's heartbeat."""
        if self._heartbeat_cob is not None:
            self.network.unsubscribe(self._heartbeat_cob, self._on_heartbeat_cb)
            self._heartbeat_cob = None
        producer = (consumer >> 16) & 0x7F
        if producer and consumer & 0xFFFF:
            self._heartbeat_cob = 0x700 + producer
            self._on_heartbeat_cb = self._guard(self._on_heartbeat)
            self.network.subscribe(self._heartbeat_cob, self._on_heartbeat_cb)

    def _on_heartbeat(self, cob_id, data, timestamp) -> None:
        with self.lock:
            self._heartbeat_at = time.monotonic()
            self._heartbeat_lost = False

    def _watch(self) -> None:
        while not self._monitor_stop.wait(MONITOR_S):
            with self.lock:
                now = time.monotonic()
                period_s = (self._get(0x1006, 0, 0) or 1000) * 1e-6
                if self.state == QSA and (self._sync_mono is None or now - self._sync_mono > 2 * period_s):
                    # SYNCs have stopped: the quick stop's ramp runs on the drive's own clock
                    self._finish_quick_stop("quick stop done, no SYNC")
                if self.node.nmt.state != "OPERATIONAL":
                    continue
                consumer_ms = self._get(0x1016, 1, 0) & 0xFFFF
                if self._heartbeat_at is not None and not self._heartbeat_lost and consumer_ms \
                        and now - self._heartbeat_at > consumer_ms / 1000:
                    self._heartbeat_lost = True
                    self._communication_error(EMCY_HEARTBEAT, "heartbeat lost")
                deadline_ms = self._get(0x1400, 5, 0)
                if self._rpdo_at is not None and not self._rpdo_lost and deadline_ms \
                        and now - self._rpdo_at > deadline_ms / 1000:
                    self._rpdo_lost = True
                    self._communication_error(EMCY_RPDO_TIMEOUT, "RPDO deadline")

    def _communication_error(self, code: int, why: str) -> None:
        self.emcys.append(code)
        self.network.send_message(0x80 + self.id, struct.pack("<HB5x", code, 0x11))  # generic | communication
        self._connection_abort(why)

    def _boot(self) -> None:
        self.node.nmt.send_command(0x82)  # state INITIALISING: canopen sends the boot-up 0x700+id [0]
        self.node.nmt.send_command(0x80)  # -> PRE-OPERATIONAL; canopen starts the heartbeat from 0x1017

    # -- values ---------------------------------------------------------------------------------
    def _var_of(self, index, sub):
        return self.node.find(index, sub)

    def has(self, index, sub=0) -> bool:
        try:
            self._var_of(index, sub)
            return True
        except SdoAbortedError:
            return False

    def value(self, index: int, sub: int = 0) -> int:
        """The object's value as the drive holds it (for tests; not over the bus)."""
        with self.lock:
            var = self._var_of(index, sub)
            return var.decode_raw(self.node.get_data(index, sub))

    def _put(self, index, sub, value) -> None:
        var = self._var_of(index, sub)
        self.node.data_store.setdefault(index, {})[sub] = var.encode_raw(int(value))

    def _get(self, index, sub=0, default=None):
        try:
            return self.value(index, sub)
        except SdoAbortedError:
            return default

    @property
    def nmt_state(self) -> str:
        return self.node.nmt.state

    @property
    def statusword(self) -> int:
        with self.lock:
            sw = _SW[self.state] | SW_REMOTE
            if self.state in (SWITCHED_ON, OE, QSA):
                sw |= SW_VOLTAGE_ENABLED
            if self.state == OE and self.mode == MODE_CST:
                sw |= SW_FOLLOWS
            return sw

    @property
    def position(self) -> int:
        units = round(self.x / self.axis.position_unit_m)
        return max(-(1 << 31), min((1 << 31) - 1, units))

    def _on_read(self, index, subindex, od):
        if index == 0x6041:
            return self.statusword
        if index == 0x6064:
            return self.position
        if index == 0x6061:
            return self.mode
        if index == 0x603F:
            return self.error_code
        return None

    # -- NMT ------------------------------------------------------------------------------------
    def _on_nmt(self, cob_id, data, timestamp) -> None:
        try:
            if len(data) != 2:
                return
            cmd, target = data[0], data[1]
            if target not in (0, self.id):
                return
            with self.lock:
                if cmd == 0x01:
                    self.node.nmt.send_command(0x01)
                    self._clear_monitors()
                elif cmd == 0x02:
                    was = self.node.nmt.state
                    self.node.nmt.send_command(0x02)
                    if was != "STOPPED":
                        self._connection_abort("NMT stopped")
                elif cmd == 0x80:
                    self.node.nmt.send_command(0x80)
                elif cmd in (0x81, 0x82):
                    self._connection_abort("NMT reset")
                    if cmd == 0x81:
                        self._power_on()
                    self._communication_defaults()
                    self._boot()
        except Exception as exc:
            self.errors.append(f"NMT: {exc!r}")

    def _connection_abort(self, why: str) -> None:
        """CiA 402 0x6007, on a communication event while Operation Enabled."""
        if self.state != OE:
            return
        option = self._get(0x6007, 0, 1)
        if option == 1:
            self._fault(0x8100, f"abort connection ({why})")
        elif option == 2:
            self._to(SOD, f"abort connection ({why}): disable voltage")
        elif option == 3:
            self._to(QSA, f"abort connection ({why}): quick stop")
            if self.node.nmt.state != "OPERATIONAL":
                self._finish_quick_stop(f"abort connection ({why}): quick stop done")

    # -- CiA 402 state machine --------------------------------------------------------------------
    def _to(self, state: str, cause: str) -> None:
        if state != self.state:
            self.history.append((cause, self.state, state))
            self.state = state

    def _fault(self, code: int, cause: str) -> None:
        self.error_code = code
        self._to(FRA, cause)
        self._to(FAULT, cause + " (fault reaction done)")

    def _finish_quick_stop(self, cause: str) -> None:
        self.v = 0.0
        self._to(SOD, cause)  # 0x605A default (2): brake on the quick stop ramp, then Switch On Disabled

    def controlword(self, cw: int, cause: str) -> None:
        """Apply a controlword (CiA 402 device control, transitions 2..12, 15, 16)."""
        with self.lock:
            fault_reset_edge = bool(cw & 0x80) and not self._fault_reset_bit
            self._fault_reset_bit = bool(cw & 0x80)
            s = self.state
            if s == FAULT:
                if fault_reset_edge:
                    self.error_code = 0
                    self._to(SOD, cause + ": fault reset")  # 15
                return
            if s == FRA:
                return
            low = cw & 0x0F
            disable_voltage = not cw & 0x02
            quick_stop = (cw & 0x06) == 0x02
            shutdown = (cw & 0x07) == 0x06
            switch_on = low == 0x07
            enable = low == 0x0F
            if s == SOD:
                if shutdown:
                    self._to(READY, cause + ": shutdown")  # 2
            elif s == READY:
                if disable_voltage or quick_stop:
                    self._to(SOD, cause + ": disable voltage / quick stop")  # 7
                elif switch_on:
                    self._to(SWITCHED_ON, cause + ": switch on")  # 3
                elif enable:
                    self._to(SWITCHED_ON, cause + ": switch on")  # 3 + 4
                    self._to(OE, cause + ": enable operation")
            elif s == SWITCHED_ON:
                if disable_voltage or quick_stop:
                    self._to(SOD, cause + ": disable voltage / quick stop")  # 10
                elif shutdown:
                    self._to(READY, cause + ": shutdown")  # 6
                elif enable:
                    self._to(OE, cause + ": enable operation")  # 4
            elif s == OE:
                if disable_voltage:
                    self._to(SOD, cause + ": disable voltage")  # 9
                elif quick_stop:
                    self._to(QSA, cause + ": quick stop")  # 11
                elif shutdown:
                    self._to(READY, cause + ": shutdown")  # 8
                elif switch_on:
                    self._to(SWITCHED_ON, cause + ": disable operation")  # 5
            elif s == QSA and disable_voltage:
                self._to(SOD, cause + ": disable voltage")  # 12
            self._put(0x6040, 0, cw)

    # -- SDO writes: what a strict drive refuses --------------------------------------------------
    def _on_write(self, index, subindex, od, data) -> None:
        with self.lock:
            self._check_write(index, subindex, od, data)

    def _check_write(self, index, sub, var, data) -> None:
        if (index, sub) in self.refuse:
            raise SdoAbortedError(self.refuse[(index, sub)])
        fmt = _FMT.get(var.data_type)
        if fmt is None or len(data) != struct.calcsize(fmt):
            return  # canopen answers 0x06070010 for a wrong length
        value = struct.unpack(fmt, bytes(data))[0]
        if index == 0x1005 and value != 0x80:
            raise SdoAbortedError(VALUE_RANGE)  # a SYNC consumer on 0x80 only
        if index == 0x1006 and value and value < self.axis.min_cycle_s * 1e6 - 1e-6:
            raise SdoAbortedError(VALUE_TOO_LOW)
        if index == 0x1019:
            if self._get(0x1006, 0, 0) != 0:
                raise SdoAbortedError(DEVICE_STATE)  # CiA 301: only while 0x1006 is 0
            if value == 1 or value > 240:
                raise SdoAbortedError(VALUE_RANGE)
        if index in (0x1400, 0x1800):
            self._check_comm(index, sub, value)
        if index in (0x1600, 0x1A00):
            self._check_mapping(index, sub, value)
        if (index, sub) == (0x1016, 1):
            self._subscribe_heartbeat(value)
        if index == 0x6007 and not 0 <= value <= 3:
            raise SdoAbortedError(VALUE_RANGE)
        if index == 0x6060:
            supported = self._get(0x6502, 0, 1 << (MODE_CST - 1))
            if value != MODE_CST or not supported & (1 << (MODE_CST - 1)):
                raise SdoAbortedError(VALUE_RANGE)  # this drive runs CST only
            self.mode = value
        if index == 0x6040:
            self.controlword(value, "SDO controlword")

    def _pdo_valid(self, comm: int) -> bool:
        return not self._get(comm, 1, 0x80000000) & 0x80000000

    def _check_comm(self, comm, sub, value) -> None:
        if sub == 1:
            if value & (1 << 29):
                raise SdoAbortedError(VALUE_RANGE)  # 29-bit COB-IDs: not supported
            old = self._get(comm, 1)
            if not value & 0x80000000:
                if self._pdo_valid(comm) and (old & 0x7FF) != (value & 0x7FF):
                    raise SdoAbortedError(VALUE_RANGE)  # CiA 301: no new COB-ID while the PDO is valid
                self._check_mapping_consistent(comm + 0x200)
            if comm == 0x1400:
                self._subscribe_rpdo(value)
        elif sub == 2:
            allowed = set(range(0, 241)) | ({254, 255} if comm == 0x1400 else {252, 253, 254, 255})
            if value not in allowed:
                raise SdoAbortedError(VALUE_RANGE)

    def _entry_object(self, entry: int):
        index, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        var = self._var_of(index, sub)  # absent: 0x06020000 / 0x06090011
        return index, sub, bits, var

    def _check_mapping(self, mapping, sub, value) -> None:
        comm = mapping - 0x200
        if self._pdo_valid(comm):
            raise SdoAbortedError(DEVICE_STATE)  # CiA 301: invalidate the PDO before its mapping changes
        if sub == 0:
            if value > 8:
                raise SdoAbortedError(VALUE_RANGE)
            bits = 0
            for s in range(1, value + 1):
                index, _esub, b, var = self._entry_object(self._get(mapping, s, 0))
                bits += b
            if bits > 64:
                raise SdoAbortedError(PDO_TOO_LONG)
            return
        if self._get(mapping, 0, 0) != 0:
            raise SdoAbortedError(DEVICE_STATE)  # CiA 301: sub 0 to 0 before the entries change
        if value == 0:
            return
        index, _esub, bits, var = self._entry_object(value)
        mappable = RPDO_MAPPABLE if mapping == 0x1600 else TPDO_MAPPABLE
        if index not in mappable or not var.pdo_mappable:
            raise SdoAbortedError(NOT_MAPPABLE)
        if bits != len(var):
            raise SdoAbortedError(PARAM_INCOMPATIBLE)

    def _check_mapping_consistent(self, mapping) -> None:
        n = self._get(mapping, 0, 0)
        for s in range(1, n + 1):
            self._entry_object(self._get(mapping, s, 0))

    def _mapping(self, mapping) -> list[tuple[int, int, int, object]]:
        n = self._get(mapping, 0, 0)
        return [self._entry_object(self._get(mapping, s, 0)) for s in range(1, n + 1)]

    def _subscribe_rpdo(self, cob_value=None) -> None:
        if self._rpdo_cob is not None:
            self.network.unsubscribe(self._rpdo_cob, self._on_rpdo_cb)
            self._rpdo_cob = None
        if cob_value is None:
            cob_value = self._get(0x1400, 1, 0x80000000)
        if not cob_value & 0x80000000:
            self._rpdo_cob = cob_value & 0x7FF
            self.network.subscribe(self._rpdo_cob, self._on_rpdo_cb)

    # -- PDOs -----------------------------------------------------------------------------------
    def _on_rpdo(self, cob_id, data, timestamp) -> None:
        with self.lock:
            if self.node.nmt.state != "OPERATIONAL" or not self._pdo_valid(0x1400):
                return
            entries = self._mapping(0x1600)
            size = sum(b for _, _, b, _ in entries) // 8
            if len(data) < size:
                self.events.append(("rpdo_too_short", len(data), size))  # CiA 301: EMCY 0x8210, not processed
                return
            kind = self._get(0x1400, 2, 255)
            if kind > 240:  # event-driven: at once
                self._apply_rpdo(bytes(data), entries, "RPDO (event)")
                return
            window_us = self._get(0x1007, 0, 0)
            if window_us:
                if self._last_sync_ts is None:
                    self.events.append(("rpdo_discarded", "no SYNC window open", self._latest_cw(data, entries)))
                    return
                late_us = (timestamp - self._last_sync_ts) * 1e6
                if late_us > window_us:
                    self.events.append(("rpdo_discarded", f"{late_us:.0f} µs after the SYNC, window {window_us} µs",
                                        self._latest_cw(data, entries)))
                    return
            if self._latched is not None:
                self.events.append(("rpdo_overwritten", self._latest_cw(self._latched, entries),
                                    self._latest_cw(data, entries)))
            self._latched = bytes(data)
            self._rpdo_at = time.monotonic()  # the deadline restarts with each RPDO taken
            self._rpdo_lost = False

    @staticmethod
    def _latest_cw(data, entries):
        off = 0
        for index, _sub, bits, _var in entries:
            if index == 0x6040:
                return struct.unpack_from("<H", data, off)[0]
            off += bits // 8
        return None

    def _apply_rpdo(self, data: bytes, entries, cause: str) -> None:
        off = 0
        cw = None
        for index, sub, bits, var in entries:
            raw = data[off:off + bits // 8]
            off += bits // 8
            if index == 0x6040:
                cw = var.decode_raw(raw)
            else:
                self.node.data_store.setdefault(index, {})[sub] = bytes(raw)
        if cw is not None:
            self.controlword(cw, cause)
        self.rpdos_applied += 1

    def _on_sync(self, cob_id, data, timestamp) -> None:
        with self.lock:
            if self.node.nmt.state != "OPERATIONAL":
                return
            self.syncs += 1
            self._sync_mono = time.monotonic()
            overflow = self._get(0x1019, 0, 0)
            if len(data) != (1 if overflow else 0):
                self.events.append(("sync_length", len(data)))  # CiA 301: EMCY 0x8240 unexpected SYNC length
            self._last_sync_ts = timestamp
            if self._latched is not None:
                latched, self._latched = self._latched, None
                self._apply_rpdo(latched, self._mapping(0x1600), "RPDO at SYNC")
            self._send_tpdo()
            self._step(self._get(0x1006, 0, 0) * 1e-6)

    def _send_tpdo(self) -> None:
        comm = 0x1800
        if not self._pdo_valid(comm):
            return
        kind = self._get(comm, 2, 255)
        if not 1 <= kind <= 240:
            return  # acyclic / event-driven TPDOs: not modelled
        self._tpdo_syncs += 1
        if self._tpdo_syncs % kind:
            return
        payload = b""
        for index, sub, bits, _var in self._mapping(0x1A00):
            payload += self.node.get_data(index, sub)[: bits // 8]
        self.network.send_message(self._get(comm, 1) & 0x7FF, payload)
        self.tpdos_sent += 1

    def _step(self, dt: float) -> None:
        rated_N = self._get(0x6076, 0, 0) / 1000.0
        if self.state == OE:
            limit = self._get(0x6072, 0, 0)
            code = max(-limit, min(limit, self._get(0x6071, 0, 0))) + self._get(0x60B2, 0, 0)
            force = code * rated_N / 1000.0
        elif self.state == QSA:  # brake at max torque until the mass stands still
            dv = self._get(0x6072, 0, 0) * rated_N / 1000.0 / self.mass * dt
            if abs(self.v) <= dv:
                self.x += self.v * dt / 2
                self._finish_quick_stop("quick stop done")
            else:
                self.v -= math.copysign(dv, self.v)
                self.x += self.v * dt
            return
        else:
            force = 0.0  # power off: no force (the mass coasts)
        self.v += force / self.mass * dt
        self.x += self.v * dt

    # -- for tests ------------------------------------------------------------------------------
    def wait(self, predicate, timeout: float = 2.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate():
                return True
            time.sleep(0.002)
        return predicate()


def make_drives(description, channel: str, node_ids=(1, 2), per_node=None, **common) -> list[LocalNodeDrive]:
    """Node node_ids[i] drives axis i of `description`; `common` options apply to both nodes,
    `per_node` = {node ID: {option: value}} to one."""
    drives = []
    try:
        for i, node_id in enumerate(node_ids):
            kw = {**common, **(per_node or {}).get(node_id, {})}
            drives.append(LocalNodeDrive(node_id, description.axes[i], channel, **kw))
    except BaseException:
        for d in drives:
            d.close()
        raise
    return drives

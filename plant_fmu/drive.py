"""One simulated CiA 402 drive node: NMT slave, object dictionary behind an SDO server, and the
CiA 402 device control of each of its axes. No bus and no clock here: `plant.py` feeds it frames.
"""
from __future__ import annotations

import logging

from canopen.objectdictionary import ODRecord, ODVariable

from . import object_dictionary as odx
from .cia402 import MODE_CST, Cia402Drive
from .sdo_server import (ABORT_LENGTH, ABORT_NO_OBJECT, ABORT_NO_SUBINDEX, ABORT_NOT_MAPPABLE,
                         ABORT_READ_ONLY, ABORT_VALUE_RANGE, ABORT_WRITE_ONLY, SdoAbort, SdoServer)

log = logging.getLogger("hil.plant")

# NMT states as the heartbeat reports them (CiA 301)
BOOTUP, STOPPED, OPERATIONAL, PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
NMT_START, NMT_STOP, NMT_PRE_OP, NMT_RESET_NODE, NMT_RESET_COMM = 0x01, 0x02, 0x80, 0x81, 0x82

# EMCY error codes (CiA 301 table 21)
EMCY_PDO_LENGTH = 0x8210       # PDO not processed due to length error
EMCY_HEARTBEAT = 0x8130        # life guard error or heartbeat error
EMCY_PROTOCOL = 0x8200         # generic protocol error (here: PDO mapping the drive cannot run)


class DriveNode:
    def __init__(self, node_id: int, axes: tuple[int, ...]):
        self.node_id = node_id
        self.axes = axes  # gantry axes served, 0 = x, 1 = y; local axis a is axes[a]
        self.od = odx.load_od(node_id, len(axes))
        self.values: dict[tuple[int, int], int] = {}
        for obj in self.od.values():
            for var in (obj.values() if isinstance(obj, ODRecord) else [obj]):
                if isinstance(var, ODVariable) and isinstance(var.default, int):
                    self.values[(var.index, var.subindex)] = var.default
        self.cia402 = [Cia402Drive() for _ in axes]
        self.target_torque = [0] * len(axes)
        self.position = [0] * len(axes)  # latched encoder counts, 0x6064
        self.velocity = [0] * len(axes)  # counts/s, 0x606C
        self.nmt_state = PRE_OPERATIONAL
        self.sdo = SdoServer(self._read, self._write)

    # -- NMT -----------------------------------------------------------------------------------
    def on_nmt(self, command: int) -> bool:
        """Apply an NMT command; True when the node must send a boot-up message."""
        if command == NMT_START:
            problem = self.mapping_problem()
            if problem:
                log.error("node %d: refuses to start: %s", self.node_id, problem)
                return False
            self.nmt_state = OPERATIONAL
        elif command == NMT_STOP:
            self.nmt_state = STOPPED
        elif command == NMT_PRE_OP:
            self.nmt_state = PRE_OPERATIONAL
        elif command in (NMT_RESET_NODE, NMT_RESET_COMM):
            self.nmt_state = PRE_OPERATIONAL
            return True
        return False

    def mapping_problem(self) -> str | None:
        """Why the configured PDO mapping is not the cyclic synchronous torque layout, or None."""
        n = len(self.axes)
        for what, rec, want in (("RPDO1", 0x1600, odx.rpdo_mapping(n)), ("TPDO1", 0x1A00, odx.tpdo_mapping(n))):
            have = [self.values.get((rec, s), 0) for s in range(1, self.values.get((rec, 0), 0) + 1)]
            if have != want:
                return (f"{what} mapping 0x{rec:04X} is [{', '.join(f'0x{v:08X}' for v in have)}], "
                        f"the drive runs [{', '.join(f'0x{v:08X}' for v in want)}]")
        return None

    @property
    def heartbeat_period_s(self) -> float:
        return self.values.get((0x1017, 0), 0) / 1000.0

    def consumer_heartbeat(self) -> tuple[int, float] | None:
        """(producer node id, timeout s) of 0x1016 sub1, or None when not configured."""
        v = self.values.get((0x1016, 1), 0)
        node, ms = (v >> 16) & 0x7F, v & 0xFFFF
        return (node, ms / 1000.0) if node and ms else None

    # -- cyclic -------------------------------------------------------------------------------
    def on_rpdo(self, controlwords, torques) -> None:
        for a, (cw, tq) in enumerate(zip(controlwords, torques)):
            self.cia402[a].on_controlword(cw)
            self.target_torque[a] = tq

    def applied_torque(self, a: int) -> int:
        """The torque the power stage applies: nothing unless Operation Enabled in CST."""
        return self.cia402[a].applied_torque(self.target_torque[a])

    def statuswords(self) -> list[int]:
        return [d.statusword for d in self.cia402]

    def fault(self, code: int) -> None:
        for d in self.cia402:
            d.fault(code)
            d.complete_fault_reaction()
        self.values[(0x1001, 0)] = 0x01  # error register: generic error

    # -- object dictionary --------------------------------------------------------------------
    def _var(self, index: int, sub: int) -> ODVariable:
        if index not in self.od:
            raise SdoAbort(ABORT_NO_OBJECT, f"0x{index:04X}")
        obj = self.od[index]
        if isinstance(obj, ODVariable):
            if sub != 0:
                raise SdoAbort(ABORT_NO_SUBINDEX, f"0x{index:04X}sub{sub}")
            return obj
        if sub not in obj:
            raise SdoAbort(ABORT_NO_SUBINDEX, f"0x{index:04X}sub{sub}")
        return obj[sub]

    def _axis_of(self, index: int) -> tuple[int, int]:
        """(base CiA 402 index, local axis) of an axis object."""
        for a in range(len(self.axes)):
            base = index - odx.AXIS_OFFSET * a
            if base in odx.AXIS_OBJECTS:
                return base, a
        return index, -1

    def _read(self, index: int, sub: int) -> bytes:
        var = self._var(index, sub)
        if var.access_type == "wo":
            raise SdoAbort(ABORT_WRITE_ONLY)
        base, a = self._axis_of(index)
        value = {
            odx.STATUSWORD: lambda: self.cia402[a].statusword,
            odx.CONTROLWORD: lambda: self.cia402[a].controlword,
            odx.MODES_DISPLAY: lambda: self.cia402[a].mode_of_operation_display,
            odx.MODES: lambda: self.cia402[a].mode_of_operation,
            odx.POSITION_ACTUAL: lambda: self.position[a],
            odx.VELOCITY_ACTUAL: lambda: self.velocity[a],
            odx.TARGET_TORQUE: lambda: self.target_torque[a],
            odx.ERROR_CODE: lambda: self.cia402[a].error_code,
        }.get(base) if a >= 0 else None
        return var.encode_raw(value() if value else self.values.get((index, sub), 0))

    def _write(self, index: int, sub: int, data: bytes) -> None:
        var = self._var(index, sub)
        if var.access_type in ("ro", "const"):
            raise SdoAbort(ABORT_READ_ONLY, f"0x{index:04X}sub{sub}")
        size = var.STRUCT_TYPES[var.data_type].size if var.data_type in var.STRUCT_TYPES else None
        if size is not None and len(data) != size:
            raise SdoAbort(ABORT_LENGTH, f"0x{index:04X}sub{sub} takes {size} bytes, got {len(data)}")
        value = var.decode_raw(data)
        base, a = self._axis_of(index)
        if a >= 0 and base == odx.CONTROLWORD:
            self.cia402[a].on_controlword(value)
        elif a >= 0 and base == odx.MODES:
            try:
                self.cia402[a].set_mode_of_operation(value)
            except ValueError as exc:
                raise SdoAbort(ABORT_VALUE_RANGE, f"0x6060 = {value}: {exc}; this drive runs "
                               f"cyclic synchronous torque ({MODE_CST})") from None
        elif a >= 0 and base == odx.TARGET_TORQUE:
            self.target_torque[a] = value
        elif index in (0x1600, 0x1A00) and sub > 0 and value:
            allowed = odx.rpdo_mapping(len(self.axes)) if index == 0x1600 else odx.tpdo_mapping(len(self.axes))
            if value not in allowed:
                raise SdoAbort(ABORT_NOT_MAPPABLE, f"0x{value:08X} in 0x{index:04X}")
        self.values[(index, sub)] = value

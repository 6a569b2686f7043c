"""Cyclic-path CAN frame layout and precompiled ``struct`` codecs (CiA 301 / CiA 402, CST).

Only boot and shutdown use the ``canopen`` package. The cyclic path (SYNC, RPDO, TPDO) is raw
bytes for python-can, packed and unpacked here with precompiled :class:`struct.Struct` objects.

Frame layouts (little endian, as CANopen)::

    RPDO1  controlword 0x6040 U16, target torque 0x6071 I16          "<Hh"   4 B per axis
    TPDO1  statusword 0x6041 U16, position actual value 0x6064 I32    "<Hi"   6 B per axis

:class:`ClassicalProfile` puts one axis on each node (RPDO1 0x200+n, TPDO1 0x180+n, classical
CAN). :class:`FdProfile` puts both axes on one node, one frame each way: RPDO ``"<HhHh"`` (8 B)
and TPDO ``"<HiHi"`` (12 B, a valid CAN FD length).

Axes are numbered 0 (x) and 1 (y).

Target torque scaling
---------------------
The bench's command is the controller's output voltage ``u`` in ±10 V (the paper's plant input).
It is carried in target torque 0x6071 (INTEGER16) with ``TORQUE_SCALE = 32767 / 10`` counts per
volt, so ±10 V maps to ±32767 counts and one count is 10 / 32767 V = 0.3052 mV. Encoding clamps
to ±10 V and rounds to the nearest count, so the quantisation error is at most half a count
(0.153 mV). -32768 is never produced.
"""

from __future__ import annotations

import struct
from typing import Iterable, Sequence

__all__ = [
    "NMT", "SYNC", "EMCY_BASE", "TPDO1_BASE", "TPDO2_BASE", "TPDO3_BASE", "TPDO4_BASE",
    "RPDO1_BASE", "RPDO2_BASE", "RPDO3_BASE", "RPDO4_BASE", "SDO_TX_BASE", "SDO_RX_BASE",
    "HEARTBEAT_BASE",
    "emcy_id", "tpdo1_id", "rpdo1_id", "sdo_tx_id", "sdo_rx_id", "heartbeat_id",
    "TORQUE_SCALE", "TORQUE_MAX_COUNTS", "VOLTS_MAX", "TORQUE_RESOLUTION_V",
    "volts_to_torque", "torque_to_volts",
    "FrameError", "ClassicalProfile", "FdProfile", "make_profile",
    "controller_can_filters", "plant_can_filters", "can_filters",
]

# ---------------------------------------------------------------------------------------------
# CiA 301 predefined connection set (11-bit COB-IDs)

NMT = 0x000
SYNC = 0x080
EMCY_BASE = 0x080
TPDO1_BASE, TPDO2_BASE, TPDO3_BASE, TPDO4_BASE = 0x180, 0x280, 0x380, 0x480
RPDO1_BASE, RPDO2_BASE, RPDO3_BASE, RPDO4_BASE = 0x200, 0x300, 0x400, 0x500
SDO_TX_BASE = 0x580   # server -> client (drive answers)
SDO_RX_BASE = 0x600   # client -> server (master requests)
HEARTBEAT_BASE = 0x700

# CiA 301 0x1019 synchronous counter overflow value: the SYNC carries a counter 1..240, so a drive
# that misses a SYNC knows it did, and which cycle the next one opens.
SYNC_COUNTER_OVERFLOW = 240


def sync_counter(k: int) -> int:
    """The counter byte of the SYNC of cycle k (k = 0 carries 1)."""
    return k % SYNC_COUNTER_OVERFLOW + 1


def syncs_missed(k_expected: int, counter: int) -> int:
    """How many SYNCs were lost before one carrying `counter`, when cycle k_expected was due."""
    return (counter - sync_counter(k_expected)) % SYNC_COUNTER_OVERFLOW

_STD_MASK = 0x7FF


def _check_node(node_id: int) -> int:
    if not 1 <= int(node_id) <= 127:
        raise ValueError(f"CANopen node-ID must be 1..127, not {node_id}")
    return int(node_id)


def emcy_id(node_id: int) -> int:
    return EMCY_BASE + _check_node(node_id)


def tpdo1_id(node_id: int) -> int:
    return TPDO1_BASE + _check_node(node_id)


def rpdo1_id(node_id: int) -> int:
    return RPDO1_BASE + _check_node(node_id)


def sdo_tx_id(node_id: int) -> int:
    return SDO_TX_BASE + _check_node(node_id)


def sdo_rx_id(node_id: int) -> int:
    return SDO_RX_BASE + _check_node(node_id)


def heartbeat_id(node_id: int) -> int:
    return HEARTBEAT_BASE + _check_node(node_id)


# ---------------------------------------------------------------------------------------------
# Target torque scaling (0x6071 INTEGER16 <-> controller volts)

VOLTS_MAX = 10.0
TORQUE_MAX_COUNTS = 32767
#: counts per volt: ±10 V <-> ±32767
TORQUE_SCALE = TORQUE_MAX_COUNTS / VOLTS_MAX
#: one count in volts (0.3052 mV)
TORQUE_RESOLUTION_V = 1.0 / TORQUE_SCALE


def volts_to_torque(u: float) -> int:
    """Controller voltage -> target torque counts: clamp to ±10 V, round to nearest, clamp."""
    u = float(u)
    if u != u:  # NaN: command nothing rather than something arbitrary
        raise ValueError("target voltage is NaN")
    u = min(VOLTS_MAX, max(-VOLTS_MAX, u))
    c = round(u * TORQUE_SCALE)
    return int(min(TORQUE_MAX_COUNTS, max(-TORQUE_MAX_COUNTS, c)))


def torque_to_volts(c: int) -> float:
    """Target torque counts -> volts (c · 10 / 32767)."""
    return int(c) * VOLTS_MAX / TORQUE_MAX_COUNTS


# ---------------------------------------------------------------------------------------------
# Codecs


class FrameError(ValueError):
    """A cyclic frame has the wrong length, an unknown COB-ID or values out of range."""


_RPDO_AXIS = struct.Struct("<Hh")     # controlword U16, target torque I16
_TPDO_AXIS = struct.Struct("<Hi")     # statusword U16, position actual I32
_RPDO_2AXES = struct.Struct("<HhHh")  # 8 B
_TPDO_2AXES = struct.Struct("<HiHi")  # 12 B


def _pair(value, what: str) -> tuple[int, int]:
    """An int applies to both axes; a 2-sequence gives (x, y)."""
    if isinstance(value, (tuple, list)):
        if len(value) != 2:
            raise ValueError(f"{what} needs one value or two (x, y), got {len(value)}")
        return int(value[0]), int(value[1])
    return int(value), int(value)


def _pack(st: struct.Struct, cob_id: int, *values) -> bytes:
    try:
        return st.pack(*values)
    except struct.error as exc:
        raise FrameError(f"COB-ID {cob_id:#05x}: cannot pack {values} as {st.format!r}: {exc}"
                         ) from None


def _unpack(st: struct.Struct, cob_id: int, data, kind: str) -> tuple:
    if len(data) != st.size:
        raise FrameError(f"{kind} COB-ID {cob_id:#05x}: expected {st.size} data bytes, "
                         f"got {len(data)}")
    return st.unpack(data)


class ClassicalProfile:
    """One axis per node on classical CAN: node ``node_ids[0]`` is x, ``node_ids[1]`` is y."""

    name = "classical"
    fd = False
    rpdo_struct = _RPDO_AXIS
    tpdo_struct = _TPDO_AXIS

    def __init__(self, node_ids: Sequence[int] = (1, 2)):
        self.node_ids = tuple(_check_node(n) for n in node_ids)
        if len(self.node_ids) != 2 or len(set(self.node_ids)) != 2:
            raise ValueError(f"ClassicalProfile needs two distinct node-IDs, got {node_ids}")
        self.rpdo_cob_ids = tuple(rpdo1_id(n) for n in self.node_ids)
        self.tpdo_cob_ids = tuple(tpdo1_id(n) for n in self.node_ids)
        self._rpdo_axis = {c: i for i, c in enumerate(self.rpdo_cob_ids)}
        self._tpdo_axis = {c: i for i, c in enumerate(self.tpdo_cob_ids)}

    def __repr__(self) -> str:
        return f"ClassicalProfile(node_ids={self.node_ids})"

    # controller side
    def encode_rpdo(self, controlword, torque_x: int, torque_y: int) -> list[tuple[int, bytes]]:
        """RPDO1 frames ``[(cob_id, data), ...]``, x first. ``controlword``: int or (x, y)."""
        cw_x, cw_y = _pair(controlword, "controlword")
        rx, ry = self.rpdo_cob_ids
        return [(rx, _pack(_RPDO_AXIS, rx, cw_x, torque_x)),
                (ry, _pack(_RPDO_AXIS, ry, cw_y, torque_y))]

    def decode_tpdo(self, cob_id: int, data) -> tuple[int, int, int]:
        """``(axis, statusword, position_actual)`` of one node's TPDO1."""
        axis = self._tpdo_axis.get(cob_id)
        if axis is None:
            raise FrameError(f"COB-ID {cob_id:#05x} is not a TPDO of {self!r}")
        sw, pos = _unpack(_TPDO_AXIS, cob_id, data, "TPDO1")
        return axis, sw, pos

    # plant side
    def encode_tpdo(self, statusword, position_x: int, position_y: int
                    ) -> list[tuple[int, bytes]]:
        """TPDO1 frames ``[(cob_id, data), ...]``, x first. ``statusword``: int or (x, y)."""
        sw_x, sw_y = _pair(statusword, "statusword")
        tx, ty = self.tpdo_cob_ids
        return [(tx, _pack(_TPDO_AXIS, tx, sw_x, position_x)),
                (ty, _pack(_TPDO_AXIS, ty, sw_y, position_y))]

    def decode_rpdo(self, cob_id: int, data) -> tuple[int, int, int]:
        """``(axis, controlword, target_torque)`` of one node's RPDO1."""
        axis = self._rpdo_axis.get(cob_id)
        if axis is None:
            raise FrameError(f"COB-ID {cob_id:#05x} is not an RPDO of {self!r}")
        cw, torque = _unpack(_RPDO_AXIS, cob_id, data, "RPDO1")
        return axis, cw, torque


class FdProfile:
    """Both axes on one node (``node_id``) and in one CAN FD frame each way.

    ``decode_tpdo`` / ``decode_rpdo`` return ``(None, (x, y), (x, y))``: ``None`` for "both
    axes", then the pair of statuswords (controlwords) and of positions (torques).
    """

    name = "fd"
    fd = True
    rpdo_struct = _RPDO_2AXES
    tpdo_struct = _TPDO_2AXES

    def __init__(self, node_id: int = 1):
        self.node_id = _check_node(node_id)
        self.node_ids = (self.node_id,)
        self.rpdo_cob_ids = (rpdo1_id(self.node_id),)
        self.tpdo_cob_ids = (tpdo1_id(self.node_id),)

    def __repr__(self) -> str:
        return f"FdProfile(node_id={self.node_id})"

    def encode_rpdo(self, controlword, torque_x: int, torque_y: int) -> list[tuple[int, bytes]]:
        cw_x, cw_y = _pair(controlword, "controlword")
        cob = self.rpdo_cob_ids[0]
        return [(cob, _pack(_RPDO_2AXES, cob, cw_x, torque_x, cw_y, torque_y))]

    def decode_tpdo(self, cob_id: int, data):
        if cob_id != self.tpdo_cob_ids[0]:
            raise FrameError(f"COB-ID {cob_id:#05x} is not the TPDO of {self!r}")
        sw_x, pos_x, sw_y, pos_y = _unpack(_TPDO_2AXES, cob_id, data, "TPDO1")
        return None, (sw_x, sw_y), (pos_x, pos_y)

    def encode_tpdo(self, statusword, position_x: int, position_y: int
                    ) -> list[tuple[int, bytes]]:
        sw_x, sw_y = _pair(statusword, "statusword")
        cob = self.tpdo_cob_ids[0]
        return [(cob, _pack(_TPDO_2AXES, cob, sw_x, position_x, sw_y, position_y))]

    def decode_rpdo(self, cob_id: int, data):
        if cob_id != self.rpdo_cob_ids[0]:
            raise FrameError(f"COB-ID {cob_id:#05x} is not the RPDO of {self!r}")
        cw_x, t_x, cw_y, t_y = _unpack(_RPDO_2AXES, cob_id, data, "RPDO1")
        return None, (cw_x, cw_y), (t_x, t_y)


def make_profile(name: str, node_ids: Sequence[int] | None = None):
    """Profile by name: ``"classical"`` (default nodes 1, 2) or ``"fd"`` (default node 1)."""
    if name == "classical":
        return ClassicalProfile(tuple(node_ids) if node_ids else (1, 2))
    if name == "fd":
        return FdProfile(node_ids[0] if node_ids else 1)
    raise ValueError(f"unknown CAN profile {name!r}; expected 'classical' or 'fd'")


# ---------------------------------------------------------------------------------------------
# Kernel filters (python-can ``can_filters``)


def _exact(ids: Iterable[int]) -> list[dict]:
    return [{"can_id": i, "can_mask": _STD_MASK, "extended": False} for i in ids]


def controller_can_filters(profile) -> list[dict]:
    """What the controller receives: the TPDOs, then each node's EMCY and heartbeat."""
    ids = list(profile.tpdo_cob_ids)
    ids += [emcy_id(n) for n in profile.node_ids]
    ids += [heartbeat_id(n) for n in profile.node_ids]
    return _exact(ids)


def plant_can_filters(profile) -> list[dict]:
    """What the plant receives: SYNC, the RPDOs, NMT and each node's SDO requests."""
    ids = [SYNC, *profile.rpdo_cob_ids, NMT]
    ids += [sdo_rx_id(n) for n in profile.node_ids]
    return _exact(ids)


def can_filters(role: str, profile) -> list[dict]:
    """``role`` is ``"controller"`` or ``"plant"``."""
    if role == "controller":
        return controller_can_filters(profile)
    if role == "plant":
        return plant_can_filters(profile)
    raise ValueError(f"unknown role {role!r}; expected 'controller' or 'plant'")

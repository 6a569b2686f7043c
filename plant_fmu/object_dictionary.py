"""The drive's object dictionary: the shipped EDS, plus the second axis of a two-axis FD node.

CiA 402 numbers the objects of a second axis in one device at an offset of 0x800 (0x6840
controlword, 0x6841 statusword, 0x6864 position actual, 0x6871 target torque, ...). The FD profile
serves both axes from one node, so its dictionary gets those objects and two more mapping entries
in 0x1600/0x1A00. Master and drive both load their dictionary from here.
"""
from __future__ import annotations

import copy
from pathlib import Path

import canopen
from canopen.objectdictionary import ODVariable

EDS_PATH = Path(__file__).with_name("gantry.eds")
AXIS_OFFSET = 0x800
AXIS_OBJECTS = (0x603F, 0x6040, 0x6041, 0x6060, 0x6061, 0x6064, 0x606C, 0x6071)

CONTROLWORD, STATUSWORD, MODES, MODES_DISPLAY = 0x6040, 0x6041, 0x6060, 0x6061
POSITION_ACTUAL, VELOCITY_ACTUAL, TARGET_TORQUE, ERROR_CODE = 0x6064, 0x606C, 0x6071, 0x603F


def axis_index(index: int, axis: int) -> int:
    return index + AXIS_OFFSET * axis


def mapping_entry(index: int, bits: int, sub: int = 0) -> int:
    """A PDO mapping entry: index << 16 | sub << 8 | length in bits."""
    return (index << 16) | (sub << 8) | bits


def rpdo_mapping(n_axes: int) -> list[int]:
    """RPDO1 of cyclic synchronous torque: controlword U16 + target torque I16 per axis."""
    out = []
    for a in range(n_axes):
        out += [mapping_entry(axis_index(CONTROLWORD, a), 16), mapping_entry(axis_index(TARGET_TORQUE, a), 16)]
    return out


def tpdo_mapping(n_axes: int) -> list[int]:
    """TPDO1: statusword U16 + position actual I32 per axis."""
    out = []
    for a in range(n_axes):
        out += [mapping_entry(axis_index(STATUSWORD, a), 16), mapping_entry(axis_index(POSITION_ACTUAL, a), 32)]
    return out


def load_od(node_id: int, n_axes: int = 1, eds: str | Path = EDS_PATH):
    """The object dictionary of a drive node with `n_axes` axes (1 or 2)."""
    od = canopen.import_od(str(eds), node_id)
    if 0x1019 not in od:
        var = ODVariable("Synchronous counter overflow value", 0x1019)
        var.data_type = canopen.objectdictionary.UNSIGNED8
        var.access_type = "rw"
        var.default = 0
        od.add_object(var)
    if n_axes == 2:
        for index in AXIS_OBJECTS:
            if index not in od:
                continue
            var = copy.copy(od[index])
            var.index = axis_index(index, 1)
            var.name = f"{var.name} axis 2"
            od.add_object(var)
        for rec_index in (0x1600, 0x1A00):
            rec = od[rec_index]
            for sub in (3, 4):
                if sub not in rec:
                    var = ODVariable(f"Mapping entry {sub}", rec_index, sub)
                    var.data_type = canopen.objectdictionary.UNSIGNED32
                    var.access_type = "rw"
                    var.default = 0
                    rec.add_member(var)
            rec[0].max = 8
    return od

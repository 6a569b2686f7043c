"""The drive's object dictionary: the shipped EDS, plus the second axis of a two-axis FD node,
with the values of the simulated drive's description (hil.drives).

CiA 402 numbers the objects of a second axis in one device at an offset of 0x800 (0x6840
controlword, 0x6841 statusword, 0x6864 position actual, 0x6871 target torque, ...). The FD profile
serves both axes from one node, so its dictionary gets those objects and two more mapping entries
in 0x1600/0x1A00. The EDS holds the "bench" description's values of the drive objects (0x6072,
0x6076, 0x60B2, the factor group); `load_od` sets each axis's from its AxisDrive.
"""
from __future__ import annotations

import copy
from collections.abc import Sequence
from pathlib import Path

import canopen
from canopen.objectdictionary import ODRecord, ODVariable

from hil.can import cia
from hil.drives import CST_SUPPORTED_BIT, PRESETS, AxisDrive, FactorGroup

EDS_PATH = Path(__file__).with_name("gantry.eds")
# 0x2100 of a drive whose description names no SYNC counter echo: a vendor object of another
# meaning, as a real drive's manufacturer area holds (a temperature [°C], read-only, not mappable)
VENDOR_TEMPERATURE_C = 35
AXIS_OBJECTS = (cia.ABORT_CONNECTION_OPTION, cia.ERROR_CODE, cia.CONTROLWORD, cia.STATUSWORD,
                cia.MODES_OF_OPERATION, cia.MODES_OF_OPERATION_DISPLAY, cia.POSITION_ACTUAL_VALUE,
                cia.VELOCITY_ACTUAL_VALUE, cia.TARGET_TORQUE, cia.MAX_TORQUE, cia.MOTOR_RATED_TORQUE,
                cia.POSITION_ENCODER_RESOLUTION, cia.GEAR_RATIO, cia.FEED_CONSTANT, cia.TORQUE_OFFSET,
                cia.SUPPORTED_DRIVE_MODES)


def axis_values(axis: AxisDrive) -> dict[tuple[int, int], int]:
    """The description's objects of one axis (index before the +0x800 of a second axis)."""
    out = {(cia.MOTOR_RATED_TORQUE, 0): axis.rated_force_mN, (cia.MAX_TORQUE, 0): axis.max_torque_permille,
           (cia.TORQUE_OFFSET, 0): axis.torque_offset_permille, (cia.SUPPORTED_DRIVE_MODES, 0): CST_SUPPORTED_BIT}
    out.update((axis.factor_group or FactorGroup()).objects())  # no factor group: 1/1, units are increments
    return out


def _copy_to_axis(obj, index: int):
    if isinstance(obj, ODRecord):
        rec = copy.deepcopy(obj)
        rec.index = index
        for var in rec.values():
            var.index = index
        rec.name = f"{obj.name} axis 2"
        return rec
    var = copy.copy(obj)
    var.index = index
    var.name = f"{var.name} axis 2"
    return var


def load_od(node_id: int, n_axes: int = 1, eds: str | Path = EDS_PATH, axes: Sequence[AxisDrive] | None = None):
    """The object dictionary of a drive node with `n_axes` axes (1 or 2); `axes` are their
    descriptions (default: the bench's)."""
    od = canopen.import_od(str(eds), node_id)
    for index, name, data_type, access in (
            (cia.SYNC_COUNTER_OVERFLOW_VALUE, "Synchronous counter overflow value", canopen.objectdictionary.UNSIGNED8, "rw"),
            (cia.HIGH_RESOLUTION_TIME_STAMP, "High resolution time stamp", canopen.objectdictionary.UNSIGNED32, "ro"),
            (cia.SYNC_COUNTER_ECHO, "SYNC counter of the cycle", canopen.objectdictionary.UNSIGNED8, "ro")):
        if index not in od:
            var = ODVariable(name, index)
            var.data_type, var.access_type, var.default = data_type, access, 0
            var.pdo_mappable = access == "ro"
            od.add_object(var)
    if n_axes == 2:
        for index in AXIS_OBJECTS:
            if index in od:
                od.add_object(_copy_to_axis(od[index], cia.axis_index(index, 1)))
    for rec_index in (cia.RPDO1_MAPPING, cia.TPDO1_MAPPING):  # room for the stamped mappings
        rec = od[rec_index]
        for sub in range(3, 9):
            if sub not in rec:
                var = ODVariable(f"Mapping entry {sub}", rec_index, sub)
                var.data_type = canopen.objectdictionary.UNSIGNED32
                var.access_type = "rw"
                var.default = 0
                rec.add_member(var)
        rec[0].max = 8
    axes = tuple(axes) if axes is not None else PRESETS["bench"].axes[:n_axes]
    if not all(axis.sync_counter_echo for axis in axes[:n_axes]):
        del od[cia.SYNC_COUNTER_ECHO]
        var = ODVariable("Drive temperature", cia.SYNC_COUNTER_ECHO)
        var.data_type, var.access_type, var.default, var.pdo_mappable = (
            canopen.objectdictionary.UNSIGNED8, "ro", VENDOR_TEMPERATURE_C, False)
        od.add_object(var)
    for a, axis in enumerate(axes[:n_axes]):
        for (index, sub), value in axis_values(axis).items():
            obj = od[cia.axis_index(index, a)]
            (obj if isinstance(obj, ODVariable) else obj[sub]).default = value
    return od

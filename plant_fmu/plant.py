"""The plant process: CiA 402 drive nodes around the gantry FMU, on one python-can bus.

On each SYNC, while any node is operational,
1. the FMU advances over the interval that just ended with the torque in force;
2. every operational node latches position actual (0x6064): the encoder at the SYNC instant, as
   a drive samples it, and sends its TPDO (statusword + position actual) at once, so the
   controller computes while
3. the torque received during the previous cycle goes into force for the next interval.
That is one period of transport delay, as on real drives, and exactly what `hil reference` models.
An RPDO that has not arrived by the next SYNC is a deadline miss: the previous torque is kept.
The nodes are independent, as drives on one bus are: each answers in its own NMT and CiA 402
state, and an axis that is not Operation Enabled gets no torque while the FMU goes on.

The drives' communication monitors (drive.py: RPDO deadline, SYNC timeout, synchronous window,
heartbeat consumer) run on the drive's clock: the frames' receive time stamps in realtime, the
virtual time k Ts of the SYNCs in lockstep (where a frame comes at the time of the last SYNC, and
a SYNC lost shows in the counter).

Lockstep mode advances the FMU by the nominal period; realtime mode by the time between the
SYNCs' receive timestamps, so timing jitter acts on the physics as it would on a machine.
Realtime also steps the FMU ahead, right after a SYNC, to the grid's time of the next one (the
earliest it can come); at that SYNC the position is carried on from there to its receive time
for the TPDO, which goes out at once, and only then does the FMU step on to that time exactly
(`_step_ahead`, `_extrapolated`): the physics leaves the SYNC-to-TPDO path.

Over hostbus and SocketCAN the cyclic path runs in C (native.py, src/cycle.c), with the same
time model; this module then keeps the drives (NMT, SDO, CiA 402, monitors, EMCY) and takes the
records. Elsewhere (udp_multicast, the in-process virtual bus, injected faults) it is Python's.
"""
from __future__ import annotations

import collections
import logging
import math
import os
import struct
import time
from dataclasses import replace
from pathlib import Path

import can
import numpy as np

from hil.can import cia
from hil.can import schedule as cs
from hil.can.bus import open_bus, recv_spin
from hil.can.canio import canio_for
from hil.can.faults import wrap
from hil.config import ENCODER_RESOLUTION_M, BusConfig, RunConfig
from hil.drives import FMU_FORCE_CONSTANT
from hil.errors import BusError
from hil.faults import Detections, Fault
from hil.native import NativeBuildError
from hil.record import PLANT_DTYPE, PlantRow, RecordWriter
from hil.rt.setup import helpers_off_loop_cpu
from hil.telemetry.publisher import RoleTelemetry

from .build import resolve_fmu
from .cia402 import State
from .drive import CommError, DriveNode
from .faults import PlantFaults
from .fmu import GantryFMU
from .native import (
    EV_FMU,
    EV_FRAME,
    EV_OUTSIDE_WINDOW,
    EV_RPDO_LENGTH,
    EV_SYNC_REPEATED,
    EV_SYNCS_MISSED,
    NativeLoop,
    fields,
    node_config,
)

log = logging.getLogger("hil.plant")

SYNC_LEAD_S = 30e-6   # realtime: start polling this long before a SYNC is due
SYNC_LATE_S = 50e-6  # and poll until this long after, then block
MAX_SYNC_GAP_US = 1_000_000  # a longer gap between two SYNCs is a step of the wall clock
GRID_CREEP_S = 0.01e-6
IDLE_S = 0.05  # the longest the loop blocks without a frame
NATIVE_DRAIN_S = 0.005  # how often the drives take what the native loop handed over


WARM_UP_SYNCS = 64


class _NoBus:
    """The scratch plant's bus (warm_up): what it sends goes nowhere, nothing comes."""

    channel_info = "no bus"

    def send(self, msg, timeout=None) -> None:
        pass

    def recv(self, timeout=None):
        return None

    def shutdown(self) -> None:
        pass


def warm_up(cfg: RunConfig, syncs: int = WARM_UP_SYNCS) -> None:
    """Realtime: run the cyclic path (SYNC, RPDO) on a scratch plant of the same drives, with its
    own FMU and no bus, record or telemetry, so that the run's first SYNCs find the interpreter's
    code specialised and the caches warm. A cold plant took 300 µs and more for each of its first
    SYNCs on this VM, and one that starts a millisecond behind the grid may not catch up."""
    scratch = Plant(replace(cfg, out=None, telemetry_connect=None, faults=[], plant_cpu=None), bus=_NoBus())
    scratch.open_scratch()
    try:
        for node in scratch.nodes:
            node.nmt_state = cia.OPERATIONAL
        t0, period = time.time() + 3600.0, cfg.period  # in the future: it steps ahead as in a run
        for k in range(syncs):
            for cob_id, data in scratch.profile.encode_rpdo(cia.CONTROLWORD_ENABLE_OPERATION, 0, 0):
                scratch.on_frame(cob_id, data, t0 + k * period - period / 4)
            scratch.on_frame(cia.SYNC, bytes([cs.sync_counter(k)]), t0 + k * period)
    finally:
        scratch.close()


class Plant:
    def __init__(self, cfg: RunConfig, bus=None, fmu=None, exit_on_stop: bool = True):
        self.cfg = cfg
        self.exit_on_stop = exit_on_stop
        self.fmu_path = None
        self.profile = cs.make_profile(cfg.profile, cfg.node_ids)
        self.sim_drives = cfg.sim_drive_description()  # what these drives are (hil.drives)
        axes = self.sim_drives.axes
        if cfg.profile == "fd":
            self.nodes = [DriveNode(self.profile.node_ids[0], (0, 1), axes)]
        else:
            self.nodes = [DriveNode(n, (a,), (axes[a],)) for a, n in enumerate(self.profile.node_ids)]
        self.by_id = {n.node_id: n for n in self.nodes}
        self._tpdo_node = {cia.tpdo1_id(n.node_id): n for n in self.nodes}
        self._tpdo_frames = cs.CyclicFrames(self._message)
        self.axis_node = {}  # gantry axis -> (node, local axis)
        for node in self.nodes:
            for local, axis in enumerate(node.axes):
                self.axis_node[axis] = (node, local)
        self.sdo_rx = {cia.sdo_rx_id(n.node_id): n for n in self.nodes}
        self.rpdo_ids = set(self.profile.rpdo_cob_ids)
        self._cyclic_ids = self.rpdo_ids | {cia.SYNC}
        # what the plant itself sends: a transport that loops frames back (udp_multicast) returns them
        self.own_ids = set(self.profile.tpdo_cob_ids) | {
            f(n.node_id) for n in self.nodes for f in (cia.sdo_tx_id, cia.emcy_id, cia.heartbeat_id)}
        self.spin_s = cfg.poll_us * 1e-6
        self._bus = bus
        self._fmu = fmu
        self.stop_requested = False
        self.counts = {"late_rpdo": 0, "bad_length": 0, "unknown_cob_id": 0, "sdo_aborts": 0, "syncs_ignored": 0,
                       "syncs_missed": 0, "syncs_overtaken": 0, "syncs_repeated": 0, "rpdo_outside_window": 0, "overdue_steps": 0, "rpdo_deadline": 0,
                       "sync_timeout": 0}
        self.unknown_ids: set[int] = set()
        self.rows = RecordWriter(Path(cfg.out) / "plant.rec" if cfg.out else None, PLANT_DTYPE)
        self.k = 0  # cycle index the next SYNC opens
        self.n = 0  # rows recorded
        self._period_us = round(cfg.period * 1e6)
        self._realtime = cfg.mode == "realtime"
        self._sync_us = 0  # the drive's clock at the last SYNC [µs]: lockstep's frames come then
        self._watch = False  # a node has a deadline or a SYNC timeout set: check the clock
        self._t0_us: int | None = None  # realtime: the drive clock's µs at the first SYNC
        self._latch_us = 0
        self._stepped_from: int | None = None
        self._inputs = (0.0, 0.0, 0.0, 0.0)
        self.bus_faults = None
        self.detections = Detections("plant", on_event=lambda **r: self._event("detected", **r))
        self.disabled_at: dict | None = None  # the first cycle an enabled axis left OPERATION ENABLED
        self._enabled = False
        self._rpdo_seen: dict[int, bytes] = {}
        self._last_sync_ts: float | None = None
        # realtime: the SYNC grid as seen here, t0 + k Ts [s, wall clock]: the earliest a SYNC has
        # come, less each SYNC's lateness (a SYNC goes out at its grid time or later, never sooner)
        self._grid_s: float | None = None
        self._backlog: collections.deque = collections.deque()  # frames read ahead of a SYNC
        self._overtaken = False  # the SYNC being handled has a newer one queued behind it
        self._spec = None  # realtime: (µs, outputs, outputs before, step µs) of the FMU stepped ahead
        self._fmu_us = 0   # realtime: the FMU's time on the latch clock [µs]
        params = cfg.plant_parameter_values()
        self._resolution = params.get("encoder_resolution", ENCODER_RESOLUTION_M)
        # the power stage: the torque demand [‰] (0x6071 + 0x60B2, limited by 0x6072) -> force at
        # the motor's true rated force -> the FMU's volts (as hil.drives.drive_to_fmu_volts)
        fc = params.get("force_constant", FMU_FORCE_CONSTANT)
        self._volts_per_code = [a.rated_force_N / 1000.0 / fc for a in axes]
        self._experiment_set = cfg.experiment_set
        self.fault_list = [Fault.from_dict(f) for f in cfg.faults]
        self.faults = PlantFaults(self.fault_list, cfg.period, on_event=self._event,
                                  axes=self.sim_drives.axes)
        self._outputs = None
        self._heartbeat_due = 0.0
        self._consumer_seen: dict[int, float] = {}
        self.was_operational = False
        self.telemetry = None
        self.publish = None
        self.publish_rows = None
        self._late_events = 0
        self._native: NativeLoop | None = None  # the cyclic path in C (native.py)
        self._late_open = False  # the native loop's last row had no RPDO
        self._pushed: tuple | None = None
        self._handed = 0  # frames the native loop had handed over at the last drain
        self.cycle_in = "python"

    # -- set-up --------------------------------------------------------------------------------
    def open_scratch(self) -> None:
        """The FMU and the state latched from it: all warm_up's scratch plant opens, and where open starts."""
        if self._fmu is None:
            self.fmu_path = resolve_fmu(self.cfg)
            self._fmu = GantryFMU(self.fmu_path, parameters=self.cfg.plant_parameter_values())
        self._outputs = self._fmu.read()
        self._latch()

    def open(self) -> None:
        self.open_scratch()
        if self._bus is None:
            # No kernel filters: a drive on a real bus sees every frame, and one it does not know
            # is logged, not silently dropped (its own transmissions never come back to it).
            self._bus = open_bus(BusConfig(**self.cfg.bus), node_ids=self.profile.node_ids)
        self._bus, self.bus_faults = wrap(self._bus, self.fault_list, self.cfg.period,
                                          self.cfg.mode == "lockstep", on_event=self._event)
        try:
            # faults of the bus, the drives and the plant act each cycle in Python; a stall or a
            # kill of a process does not
            python_faults = any(f.category in ("bus", "drive", "plant") for f in self.fault_list)
            io = canio_for(self._bus) if not python_faults else None
            if io is not None:
                self._native = NativeLoop(io, self._fmu, self.cfg, self._volts_per_code, self._resolution,
                                          self._experiment_set, strict=any(n.strict for n in self.nodes))
                self.cycle_in = "c"
        except NativeBuildError as exc:
            log.warning("plant: the cyclic path runs in Python (its C loop is not available: %s)", exc)
        if self.telemetry is None:
            helpers_off_loop_cpu(self.cfg, self.cfg.plant_cpu)
            self.telemetry = RoleTelemetry(self.cfg, "plant", loop_in_python=self._native is None)
            self.publish = self.telemetry.push
            self.publish_rows = self.telemetry.push_rows
        if self._realtime and self._native is None:
            warm_up(self.cfg)
        for node in self.nodes:
            self._send(cia.heartbeat_id(node.node_id), bytes([cia.BOOTUP]))

    @property
    def native_loop(self) -> NativeLoop | None:
        """The cyclic path in C, once `open` built it (None: the cycle runs in Python)."""
        return self._native

    def close(self) -> None:
        if self._native is not None:
            self._native.close()
        if self.telemetry is not None:
            self.telemetry.event("end", cycles=self.k, counts=self.counts)
            self.telemetry.close()
            self.telemetry = None
        if self._fmu is not None:
            self._fmu.close()
        if self._bus is not None:
            self._bus.shutdown()

    # -- the loop ------------------------------------------------------------------------------
    def serve(self, timeout: float | None = None) -> None:
        """Handle frames until NMT stop after operation (if so configured), a stop request or timeout."""
        if self._native is not None:
            return self._serve_native(timeout)
        end = None if timeout is None else time.monotonic() + timeout
        bus = self._bus
        in_process = BusConfig(**self.cfg.bus).in_process
        if in_process:
            self.spin_s = 0.0  # threads of one process: polling only fights for the GIL
        spin = 0.0
        anticipate = self.cfg.mode == "realtime" and not in_process
        period = self.cfg.period
        backlog = self._backlog
        while not self.stop_requested:
            # while a drive watches the master's heartbeat, or its RPDO deadline or SYNC timeout
            # runs, wake at least once a period: a loss is seen within its time plus one period
            idle = min(IDLE_S, period) if self._consumer_seen or self._watch else IDLE_S
            if backlog:
                msg = backlog.popleft()
            elif anticipate and self._grid_s is not None:
                # Realtime: sleep on a timer until just before the next SYNC is due on the grid,
                # then poll for it. Not on the socket: a frame that comes meanwhile (the RPDO) waits
                # in it and wakes no one, so neither its sender pays for a wake-up (an IPI, 10-20 µs
                # in this VM) nor this loop (35-50 µs), and the SYNC is read within µs of coming.
                # The poll window costs CPU the logger on this core needs. Receive timestamps are
                # wall-clock (CLOCK_REALTIME) seconds.
                now = time.time()
                due = self._grid_s + self.k * period
                if now < due - SYNC_LEAD_S:
                    time.sleep(due - SYNC_LEAD_S - now)
                    msg = bus.recv(0.0)
                else:
                    msg = recv_spin(bus, idle, max(0.0, due + SYNC_LATE_S - now))
            else:
                msg = recv_spin(bus, idle, spin)
                # poll for the next frame of the cycle once the cycle is running; sleep otherwise
                spin = self.spin_s if msg is not None and msg.arbitration_id in self._cyclic_ids else 0.0
            if isinstance(msg, can.Message):
                if anticipate and msg.arbitration_id == cia.SYNC:
                    while (queued := bus.recv(0.0)) is not None:
                        backlog.append((queued.arbitration_id, queued.data, queued.timestamp))
                msg = (msg.arbitration_id, msg.data, msg.timestamp)
            if msg is not None:
                if anticipate and msg[0] == cia.SYNC:
                    # a plant behind the grid answers only the newest SYNC: the master has given
                    # up on the older ones (held), and answering them would keep it behind
                    self._overtaken = self._sync_queued()
                self.on_frame(*msg)
            elif self._watch and self._realtime:  # nothing came: the deadlines run on
                self.check_timers(int(time.time() * 1e6))
            now = time.monotonic()
            if now >= self._heartbeat_due:
                self._heartbeats(now)
            if self._consumer_seen:
                self._check_consumers(now)
            if end is not None and now > end:
                raise TimeoutError(f"plant: no end of run within {timeout} s")
            if self.exit_on_stop and self.was_operational and all(n.nmt_state == cia.STOPPED for n in self.nodes):
                break

    def on_frame(self, cob_id: int, data, timestamp: float) -> None:
        """A frame received at `timestamp`."""
        if self._watch and self._realtime and self._native is None:
            # the time the frame came, before what it brings: a SYNC later than its timeout is
            # one lost, even when the loop reads it at once. With the loop in C the frames handed
            # over here are not the cycle's and come before the drain's SYNC and RPDO times:
            # _serve_native checks the monitors after the drain instead
            self.check_timers(int(timestamp * 1e6))
        if cob_id == cia.SYNC:
            self.on_sync(timestamp, data[0] if len(data) == 1 else None)
        elif cob_id in self.rpdo_ids:
            self.on_rpdo(cob_id, data, timestamp, checked=self._native is not None)
        elif cob_id in self.sdo_rx:
            node = self.sdo_rx[cob_id]
            before = len(node.sdo.aborts)
            reply = node.sdo.handle(bytes(data))
            if len(node.sdo.aborts) > before:
                self.counts["sdo_aborts"] += 1
                index, sub, code = node.sdo.aborts[-1]
                log.warning("node %d: SDO abort 0x%08X for 0x%04X sub %d", node.node_id, code, index, sub)
            if reply is not None:
                self._send(cia.sdo_tx_id(node.node_id), reply)
            self._arm()
        elif cob_id == cia.NMT:
            self.on_nmt(data)
        elif cob_id in self.own_ids:
            return
        elif cia.HEARTBEAT_BASE < cob_id < cia.HEARTBEAT_BASE + 0x80:
            self._consumer_seen[cob_id - cia.HEARTBEAT_BASE] = time.monotonic()
        else:
            self.counts["unknown_cob_id"] += 1
            self.detections.saw("unexpected_frames", self.k, cob_id=cob_id)
            if cob_id not in self.unknown_ids:
                self.unknown_ids.add(cob_id)
                log.warning("plant: ignoring frame with unknown COB-ID 0x%03X", cob_id)

    def on_nmt(self, data) -> None:
        if len(data) != 2:
            self.counts["bad_length"] += 1
            log.warning("plant: NMT frame of %d bytes, expected 2", len(data))
            return
        command, target = data[0], data[1]
        for node in self.nodes:
            if target in (0, node.node_id):
                if node.on_nmt(command):
                    self._send(cia.heartbeat_id(node.node_id), bytes([cia.BOOTUP]))
                if command == cia.NMT_START and node.nmt_state == cia.OPERATIONAL:
                    self.was_operational = True
                    self._consumer_seen.clear()
                    # the TPDO carries what the master mapped (with or without the SYNC stamps)
                    self.profile = cs.make_profile(self.cfg.profile, self.cfg.node_ids, stamped=node.stamped)
                elif command == cia.NMT_START:
                    self._emcy(node, cia.EMCY_PROTOCOL)
        self._arm()
        self._note_enabled()

    def _arm(self) -> None:
        self._watch = any(n.nmt_state == cia.OPERATIONAL and (n.deadline_us or (n.sync_timeout_factor and n.cycle_period_us))
                          for n in self.nodes)

    def check_timers(self, now_us: int) -> None:
        """Each node's RPDO deadline and SYNC timeout at `now_us` on the drive's clock."""
        for node in self.nodes:
            for err in node.expired(now_us):
                self.counts[err.what] += 1
                self.detections.saw(err.what, self.k, node=node.node_id, for_us=err.info_us)
                self.comm_error(node, err)

    def on_rpdo(self, cob_id: int, data, timestamp: float | None = None, checked: bool = False) -> None:
        """An RPDO, received at `timestamp` (realtime; None: at the last SYNC); `checked`: the
        native loop took it in its window already (and its torque)."""
        try:
            axis, controlword, torque = self.profile.decode_rpdo(cob_id, data)
        except cs.FrameError as exc:
            self.counts["bad_length"] += 1
            log.warning("plant: %s", exc)
            node = self.by_id.get(cob_id - cia.RPDO1_BASE) or self.nodes[0]
            self._emcy(node, cia.EMCY_PDO_LENGTH)
            return
        if self._rpdo_seen.get(cob_id) == data:  # the same frame twice in one cycle
            self.detections.saw("rpdo_duplicate", self.k, cob_id=cob_id)
        self._rpdo_seen[cob_id] = bytes(data)
        node = self.nodes[0] if axis is None else self.axis_node[axis][0]
        if node.nmt_state != cia.OPERATIONAL:
            return
        now_us = int(timestamp * 1e6) if self._realtime and timestamp is not None else self._sync_us
        outside = None if checked else node.rpdo_window(now_us)
        if outside is not None:  # not processed: the torque of the last one stays in force
            self.counts["rpdo_outside_window"] += 1
            if outside.reason:
                self.detections.saw(outside.what, self.k, node=node.node_id, after_sync_us=outside.info_us)
                log.warning("node %d: %s", node.node_id, outside.reason)
                self._emcy(node, outside.code, outside.info_us)
            return
        self.detections.cleared("rpdo_outside_window")
        if axis is None:  # one frame for both axes
            node.on_rpdo(controlword, torque, at_once=checked)
        else:
            node.on_rpdo((controlword,), (torque,), at_once=checked)
        if self._enabled:
            self._note_enabled()

    def on_sync(self, timestamp: float, counter: int | None = None) -> None:
        """SYNC k, in the order of the cycle (as CANopenNode's CO_process_SYNC, _TPDO, _RPDO):
        which cycle it opens, its time on the drive's clock, the FMU to that time, the latch and
        the TPDOs, the torque received since the last SYNC into force, the step ahead, the row.

        The latch time is the SYNC's time on the drive's clock in whole µs (0x1013's unit):
        lockstep takes k Ts (virtual time), realtime the SYNC's time stamp. The FMU integrates
        exactly to it, so the position sent is the position at the time the TPDO says."""
        t_read = time.time()
        overtaken, self._overtaken = self._overtaken, False
        live = [n for n in self.nodes if n.nmt_state == cia.OPERATIONAL]
        if not live:
            self.counts["syncs_ignored"] += 1
            return
        k = self._sync_cycle(live, timestamp, counter)
        if k is None:
            return
        for node in live:  # the controlwords held since the last SYNC (a strict drive) take effect
            node.at_sync()
        sync_period = timestamp - self._last_sync_ts if self._last_sync_ts is not None else 0.0
        self._last_sync_ts = timestamp
        latch_us, dt = self._sync_time(k, timestamp)
        if self.faults:
            self.faults.at_sync(self, k)
        spec = self._fmu_to_sync(latch_us, dt)
        self._latch(k, latch_us)
        t_sent = None if overtaken else self._send_tpdos(k, latch_us)
        if overtaken:  # no TPDO: a newer SYNC is queued (realtime, a plant behind the grid)
            self.counts["syncs_overtaken"] += 1
        if spec is not None and latch_us > spec[0]:  # the FMU exactly to this SYNC, the TPDO out
            self._fmu.do_step((latch_us - spec[0]) * 1e-6)
            self._outputs = self._fmu.read()
            self._fmu_us = latch_us
        late = self._rpdos_of_the_cycle(k, live)
        torque, disturbance = self._into_force(k)
        if self._realtime and not self.faults and self._grid_s is not None:
            self._step_ahead(k + 1)
        self._record(k, latch_us, torque, disturbance, sync_period, t_read - timestamp,
                     None if t_sent is None else t_sent - timestamp, late)
        self.k = k + 1

    def _sync_cycle(self, live, timestamp: float, counter: int | None) -> int | None:
        """The cycle a SYNC opens: by its counter where the drives count SYNCs (0x1019 > 1), the
        next one otherwise; None for the last SYNC again (a duplicate)."""
        k = self.k
        if counter is None or live[0].values.get((cia.SYNC_COUNTER_OVERFLOW_VALUE, 0), 0) <= 1:
            return k
        missed = cs.syncs_missed(k, counter)
        if self._realtime and self._last_sync_ts is not None:
            # the counter wraps every SYNC_COUNTER_OVERFLOW SYNCs (48 ms at 0.2 ms): a longer
            # stall of the master shows in the time since the last SYNC only
            gap = round((timestamp - self._last_sync_ts) / self.cfg.period) - 1
            missed += cs.SYNC_COUNTER_OVERFLOW * max(0, round((gap - missed) / cs.SYNC_COUNTER_OVERFLOW))
        if missed == cs.SYNC_COUNTER_OVERFLOW - 1 and k > 0:
            self.counts["syncs_repeated"] += 1
            self.detections.saw("sync_repeated", k, episode=False)
            return None
        if missed:
            self.counts["syncs_missed"] += missed
            self.detections.saw("sync_missed", k, episode=False, missed=missed)
        return k + missed

    def _sync_time(self, k: int, timestamp: float) -> tuple[int, float]:
        """(latch time [µs on the drive's clock], the interval since the last SYNC [s]); the
        SYNC seen by the drives' monitors."""
        if self._realtime:
            grid = timestamp - k * self.cfg.period
            # creeps 0.01 µs per SYNC (50 ppm) toward the SYNCs: follows a wall clock slewed slower
            self._grid_s = grid if self._grid_s is None else min(self._grid_s + GRID_CREEP_S, grid)
            t_us = round(timestamp * 1e6)
            if self._t0_us is None:
                self._t0_us = t_us
            latch_us = t_us - self._t0_us
            if self._stepped_from is not None and not 0 < latch_us - self._latch_us < MAX_SYNC_GAP_US:
                # the wall clock stepped: this SYNC counts as one nominal period after the last
                latch_us = self._latch_us + self._period_us
                self._t0_us = t_us - latch_us
                self._grid_s = grid
            dt = (latch_us - self._latch_us) * 1e-6
        else:
            latch_us = k * self._period_us
            dt = self.cfg.period  # lockstep: virtual time, the reference's step exactly
        self._sync_us = now_us = int(timestamp * 1e6) if self._realtime else latch_us
        if self._watch and not self._realtime:  # lockstep: the deadlines at this SYNC's time
            self.check_timers(now_us)
        for node in self.nodes:
            node.saw_sync(now_us)
        return latch_us, dt

    def _fmu_to_sync(self, latch_us: int, dt: float):
        """The outputs at the SYNC: carried on from the step ahead to its time (returns that
        step, which the FMU still has to be brought from exactly), or the FMU stepped to it."""
        spec, self._spec = self._spec, None
        if self._stepped_from is not None:  # the interval since the last SYNC
            if spec is not None and latch_us - spec[0] > self._period_us:
                spec = None  # ticks were skipped: the FMU steps on to this SYNC exactly, not carried on
            if spec is not None:  # stepped ahead to the grid's time of this SYNC: from there to it
                self._outputs = self._extrapolated(spec, latch_us)
            else:
                fmu = self._fmu
                fmu.set_inputs(*self._inputs)
                if not self._realtime:
                    fmu.do_step(dt)
                elif latch_us > self._fmu_us:  # (not after a SYNC earlier than the grid: it is there)
                    fmu.do_step((latch_us - self._fmu_us) * 1e-6)
                    self._fmu_us = latch_us
                self._outputs = fmu.read()
        self._stepped_from = latch_us
        self._latch_us = latch_us
        return spec

    def _send_tpdos(self, k: int, latch_us: int) -> float:
        """What the drives measured at this SYNC, sent at once; returns when."""
        tpdo_node, frame, send = self._tpdo_node, self._tpdo_frames, self._bus.send
        for cob_id, data in self.profile.encode_tpdo(self._statuswords(), *self._enc, cs.sync_counter(k), latch_us):
            if tpdo_node[cob_id].nmt_state == cia.OPERATIONAL:
                send(frame(cob_id, data))
        return time.time()

    def _rpdos_of_the_cycle(self, k: int, live) -> bool:
        """Whether an RPDO was missing this cycle (a node that got none since the last SYNC)."""
        late = False
        for node in live:
            if node.cycles and not node.rpdo_fresh:
                late = True
            node.rpdo_fresh = False
            node.cycles += 1
        if late:
            self.counts["late_rpdo"] += 1
            self.detections.saw("rpdo_missing", k)
            if self.publish is not None and self._late_events < 100:  # the rest are in the samples
                self._late_events += 1
                self.telemetry.event("late", frame="RPDO", cycle=k)
        else:
            self.detections.cleared("rpdo_missing")
        self._rpdo_seen.clear()
        return late

    def _into_force(self, k: int) -> tuple[tuple[int, int], tuple[float, float]]:
        """The torque received since the last SYNC and the set's disturbance, in force from now:
        ((torque codes), (d_x, d_y))."""
        tx, ty = self._applied_torque(0), self._applied_torque(1)
        d_x, d_y = self._experiment_set.disturbance(k, self.cfg.period)
        if self.faults:
            tx, ty = self.faults.torque(k, 0, tx), self.faults.torque(k, 1, ty)
            d_x, d_y = self.faults.disturbance(k, d_x, d_y)
        self._inputs = (tx * self._volts_per_code[0], ty * self._volts_per_code[1], d_x, d_y)
        for node in self.nodes:
            node.complete_quick_stop()
        self._note_enabled(k)
        return (tx, ty), (d_x, d_y)

    def _record(self, k: int, latch_us: int, torque, disturbance, sync_period: float, read_s: float,
                tpdo_s: float | None, late: bool) -> None:
        enc_x, enc_y, x, y, vx, vy, fx, fy = self._outputs
        row = PlantRow(k=k, t=latch_us * 1e-6, enc_x=enc_x, enc_y=enc_y, x=x, y=y, vx=vx, vy=vy, force_x=fx,
                       force_y=fy, d_x=disturbance[0], d_y=disturbance[1], torque_x=torque[0], torque_y=torque[1],
                       sync_period_s=sync_period, sync_read_ns=int(read_s * 1e9),
                       sync_to_tpdo_ns=-1 if tpdo_s is None else int(tpdo_s * 1e9), rpdo_late=late)
        self.rows.append(row)
        self.n += 1
        if self.publish is not None:
            self.publish(row)

    # -- the cyclic path in C (native.py) --------------------------------------------------------
    def _serve_native(self, timeout: float | None) -> None:
        """The loop in C answers the SYNCs; here the drives take what it hands over: the frames
        that are not the cycle's, every SYNC's record, and the monitors' clocks."""
        loop = self._native
        end = None if timeout is None else time.monotonic() + timeout
        log.info("plant: the cyclic path runs in C (plant_fmu/src/cycle.c) on %s", self._bus.channel_info)
        self._push_nodes()
        prio = max(1, self.cfg.rt_priority - 1) if self.cfg.rt_priority else None
        loop.start(self._outputs, prio, self.cfg.plant_cpu, self._realtime)
        try:
            while not self.stop_requested:
                loop.wait(NATIVE_DRAIN_S)
                # the monitors' clocks are read before the drain: the SYNC, RPDO and heartbeat times
                # it hands over are then at least as new, so a delay of this thread (below the loop's
                # priority) between the two never looks like a frame that did not come
                now, wall_us = time.monotonic(), int(time.time() * 1e6)
                # ... and no later than what the loop has taken in: a loop that did not run (its
                # CPU stalled) has not seen the SYNCs waiting in its socket, which came on time
                seen_us = loop.seen_us
                if seen_us:
                    wall_us = min(wall_us, seen_us)
                self._drain_native()
                if loop.error is not None or not loop.running:
                    break
                if now >= self._heartbeat_due:
                    self._heartbeats(now)
                if self._consumer_seen:
                    self._check_consumers(now)
                if self._watch:
                    self.check_timers(wall_us if self._realtime else self._sync_us)
                self._push_nodes()
                loop.acted_on(self._handed)
                if end is not None and now > end:
                    raise TimeoutError(f"plant: no end of run within {timeout} s")
                if self.exit_on_stop and self.was_operational and all(n.nmt_state == cia.STOPPED for n in self.nodes):
                    break
        finally:
            loop.stop()
            self._drain_native()
        if loop.error is not None:
            raise loop.error
        if loop.result < 0:
            raise BusError(f"plant: {self._bus.channel_info}: the bus failed: {os.strerror(-loop.result)}")

    def _drain_native(self) -> None:
        loop = self._native
        self._handed = loop.frames_handed  # before the events: all of these are in the ring
        for e in loop.events.read():
            self._native_event(e)
        rows = loop.rows.read()
        if rows.size:
            self._native_rows(rows)
        counts = loop.counts()
        for name in ("syncs_overtaken", "syncs_missed", "syncs_repeated", "syncs_ignored", "rpdo_outside_window",
                     "overdue_steps"):
            self.counts[name] = counts[name]
        self.counts["records_lost"] = loop.rows.lost  # rows the ring had no room for (Python too far behind)
        for i, node in enumerate(self.nodes):
            sync_us, rpdo_us = loop.last_times_us(i)
            if sync_us and sync_us != node.last_sync_us:
                node.saw_sync(sync_us)
                self._sync_us = sync_us
            if rpdo_us and rpdo_us != node.rpdo_at:
                node.saw_rpdo(rpdo_us)
        if loop.fmu_status > 1:
            self._fmu.check_status("the FMU's step in the native loop", loop.fmu_status)

    def _native_event(self, e) -> None:
        kind, k, can_id = int(e["kind"]), int(e["k"]), int(e["can_id"])
        data = bytes(e["data"][:e["len"]])
        if kind == EV_FRAME:
            if can_id & 0xE0000000:  # extended, remote or error frames are no CANopen frame
                self.counts["unknown_cob_id"] += 1
                return
            self.on_frame(can_id, data, int(e["stamp_ns"]) * 1e-9)
        elif kind == EV_OUTSIDE_WINDOW:
            node = self.by_id.get(can_id - cia.RPDO1_BASE) or self.nodes[0]
            late = int(e["value"])
            reason = f"RPDO {late} µs after its SYNC, outside the synchronous window 0x1007 = {node.window_us} µs"
            self.detections.saw("rpdo_outside_window", k, node=node.node_id, after_sync_us=late)
            log.warning("node %d: %s", node.node_id, reason)
            self._emcy(node, cia.EMCY_SYNC_WINDOW, late)
        elif kind == EV_RPDO_LENGTH:
            self.counts["bad_length"] += 1
            node = self.by_id.get(can_id - cia.RPDO1_BASE) or self.nodes[0]
            log.warning("plant: RPDO1 COB-ID %#05x: expected %d data bytes, got %d", can_id,
                        self.profile.rpdo_struct.size, len(data))
            self._emcy(node, cia.EMCY_PDO_LENGTH)
        elif kind == EV_SYNC_REPEATED:
            self.detections.saw("sync_repeated", k, episode=False)
        elif kind == EV_SYNCS_MISSED:
            self.detections.saw("sync_missed", k, episode=False, missed=int(e["value"]))
        elif kind == EV_FMU:
            self._fmu.check_status("the FMU's step in the native loop", int(e["value"]))

    def _native_rows(self, rows) -> None:
        self.rows.extend(rows)
        if self.publish_rows is not None:
            self.publish_rows(rows)
        late = rows["rpdo_late"] != 0
        self.counts["late_rpdo"] += int(late.sum())
        for i in np.flatnonzero(late | np.concatenate(([self._late_open], late[:-1]))):
            if not late[i]:  # a cycle with its RPDO ends an episode of late ones
                self.detections.cleared("rpdo_missing")
                continue
            k = int(rows["k"][i])
            self.detections.saw("rpdo_missing", k)
            if self.publish is not None and self._late_events < 100:  # the rest are in the samples
                self._late_events += 1
                self.telemetry.event("late", frame="RPDO", cycle=k)
        self._late_open = bool(late[-1])
        last = rows[-1]
        self.k = int(last["k"]) + 1
        self.n += int(rows.size)
        self._outputs = self._native.outputs
        self._latch(self.k - 1, round(float(last["t"]) * 1e6))  # what an SDO read of 0x6064 sees
        for node in self.nodes:
            node.complete_quick_stop()
        self._note_enabled(self.k - 1)

    def _push_nodes(self) -> None:
        """Tell the loop what the nodes are now, where that changed."""
        nodes = [node_config(n, self.profile) for n in self.nodes]
        key = tuple(fields(n) for n in nodes)
        if key != self._pushed:
            self._native.set_nodes(nodes)
            self._pushed = key

    # -- stepping ahead (realtime) ----------------------------------------------------------------
    def _step_ahead_to(self, k_next: int) -> tuple[int, int] | None:
        """(due µs, step µs) of the step ahead to the grid's time of SYNC k_next, the earliest it
        can come, or None where none is to be taken: the plant is behind (its time has passed:
        the work would only be added to its cycle), or that time is off by more than two
        periods (a step of the wall clock)."""
        due_s = self._grid_s + k_next * self.cfg.period
        if time.time() >= due_s:
            return None
        due_us = round(due_s * 1e6) - self._t0_us
        h_us = due_us - self._fmu_us
        return (due_us, h_us) if 0 < h_us <= 2 * self._period_us else None

    def _step_ahead(self, k_next: int) -> None:
        """Step the FMU, with the inputs just applied, to the grid's time of SYNC k_next: the
        interval's physics then leaves the path from that SYNC to its TPDO."""
        step = self._step_ahead_to(k_next)
        if step is None:
            return
        due_us, h_us = step
        fmu = self._fmu
        before = self._outputs
        fmu.set_inputs(*self._inputs)
        fmu.do_step(h_us * 1e-6)
        self._spec = (due_us, fmu.read(), before, h_us)
        self._fmu_us = due_us

    def _sync_queued(self) -> bool:
        """A SYNC waits in the backlog (realtime): the plant is behind the grid."""
        return any(m[0] == cia.SYNC for m in self._backlog)

    def _extrapolated(self, spec, latch_us: int) -> tuple:
        """The outputs at latch_us from those at the grid's time (spec[0]): position and speed
        carried on at the interval's mean acceleration (0.1 nm at 20 µs and 0.5 m/s²), encoder
        counts rounded as the FMU rounds them (gantry_model.c: floor(q / res + 0.5))."""
        due_us, out, before, h_us = spec
        e = (latch_us - due_us) * 1e-6
        if e == 0:
            return out
        _enc_x, _enc_y, x, y, vx, vy, fx, fy = out
        ax, ay = (vx - before[4]) / (h_us * 1e-6), (vy - before[5]) / (h_us * 1e-6)
        x, y = x + (vx + 0.5 * ax * e) * e, y + (vy + 0.5 * ay * e) * e
        res = self._resolution
        return (math.floor(x / res + 0.5), math.floor(y / res + 0.5), x, y, vx + ax * e, vy + ay * e, fx, fy)

    # -- helpers -------------------------------------------------------------------------------
    def _latch(self, k: int = 0, latch_us: int = 0) -> None:
        enc_x, enc_y, _x, _y, vx, vy = self._outputs[:6]
        enc, res = (enc_x, enc_y), self._resolution
        if self.faults:
            enc = (self.faults.encoder(0, enc_x), self.faults.encoder(1, enc_y))
        self._enc = enc
        for axis, (node, local) in self.axis_node.items():
            node.position[local] = enc[axis]
            node.velocity[local] = round((vx, vy)[axis] / res)
        for node in self.nodes:
            node.stamp_us, node.sync_counter = latch_us, cs.sync_counter(k)

    def _statuswords(self) -> tuple[int, int]:
        """(x, y): each node's statuswords once (a node of both axes gives both)."""
        (node_x, local_x), (node_y, local_y) = self.axis_node[0], self.axis_node[1]
        words_x = node_x.statuswords()
        return words_x[local_x], (words_x if node_y is node_x else node_y.statuswords())[local_y]

    # -- what faults act on ------------------------------------------------------------------
    def latched_counts(self) -> tuple[int, int]:
        return self._enc

    def fmu_parameter(self, name: str) -> float:
        return self._fmu.get_real(name)

    def set_fmu_parameter(self, name: str, value: float) -> None:
        self._fmu.set_parameter(name, value)

    def drive_fault(self, node: DriveNode, code: int, reason: str) -> None:
        """A fault in the drive: FAULT in its statusword (torque off) and its EMCY."""
        node.fault(code)
        self._emcy(node, code)
        log.error("node %d: %s: fault 0x%04X", node.node_id, reason, code)
        self._event("fault", node=node.node_id, code=code, reason=reason, cycle=self.k)
        self._note_enabled()

    def drive_reset(self, node: DriveNode) -> None:
        """The drive resets (a brown-out, a watchdog): its boot-up message, pre-operational."""
        node.on_nmt(cia.NMT_RESET_NODE)
        node.reset_device_control()
        self._send(cia.heartbeat_id(node.node_id), bytes([cia.BOOTUP]))
        self._event("drive_reset", node=node.node_id, cycle=self.k)
        self._arm()
        self._note_enabled()

    def _note_enabled(self, k: int | None = None) -> None:
        """Track whether every axis is in OPERATION ENABLED; note the first cycle one left it."""
        enabled = all(d.state is State.OPERATION_ENABLED for n in self.nodes for d in n.cia402)
        if self._enabled and not enabled and self.disabled_at is None:
            self.disabled_at = {"cycle": self.k if k is None else k, "t_wall": time.time(),
                                "states": self.drive_states()}
        self._enabled = enabled

    def done_report(self) -> dict:
        """What the plant tells `hil run` at the end: counts, what it injected and detected, how
        its drives ended."""
        native = self._native.counts() if self._native else {}
        loop = {"cycle_in": self.cycle_in, "cpu_share": self._native.cpu_share if self._native else None,
                "lead_us": native["lead_ns"] / 1e3 if native else None,
                # lockstep: SYNCs answered before Python had acted on the frames handed to it
                "python_late": native.get("python_late"),
                # realtime: SYNCs already queued when the loop woke for them (its lead was too
                # short), and the share of the run's time it spent polling for them
                "syncs_at_wake": native.get("syncs_at_wake"),
                "poll_share": self._native.poll_share if self._native else None}
        return {"cycles": self.k, "counts": self.counts, "detections": self.detections.to_list(), "loop": loop,
                "disabled_at": self.disabled_at, "injected": self.faults.injected,
                "drive_states": self.drive_states(),
                "bus_faults": self.bus_faults.stats() if self.bus_faults else [],
                "bus_errors": self.bus_faults.bus_errors if self.bus_faults else 0}

    def drive_states(self) -> list[str]:
        """The CiA 402 state of every axis, e.g. at the end of a run."""
        return [d.state.name for n in self.nodes for d in n.cia402]

    def _event(self, kind: str, **fields) -> None:
        if self.telemetry is not None:
            self.telemetry.event(kind, **fields)

    def _applied_torque(self, axis: int) -> int:
        node, local = self.axis_node[axis]
        return node.applied_torque(local)

    @staticmethod
    def _message(cob_id: int, data: bytes) -> can.Message:
        return can.Message(arbitration_id=cob_id, data=data, is_extended_id=False, is_fd=len(data) > 8,
                           bitrate_switch=len(data) > 8)

    def _send(self, cob_id: int, data: bytes) -> None:
        self._bus.send(self._message(cob_id, data))

    def comm_error(self, node: DriveNode, err: CommError) -> None:
        """A communication error in the drive: its EMCY (always) and each axis's reaction by its
        abort connection option code 0x6007."""
        reactions = node.react(err.code)
        self._emcy(node, err.code, err.info_us)
        reason = f"{err.reason}; 0x6007: {', '.join(reactions)}"
        log.error("node %d: %s: EMCY 0x%04X", node.node_id, reason, err.code)
        self._event("fault", node=node.node_id, code=err.code, reason=reason, cycle=self.k)
        self._note_enabled()

    def _emcy(self, node: DriveNode, code: int, info: int = 0) -> None:
        """EMCY: code, error register 0x1001, then (as CANopenNode) a byte 0 and a U32 of what the
        drive measured (here µs)."""
        self._send(cia.emcy_id(node.node_id), struct.pack("<HBxI", code, node.values.get((cia.ERROR_REGISTER, 0), 0),
                                                          min(max(int(info), 0), 0xFFFFFFFF)))

    def _heartbeats(self, now: float) -> None:
        period = min((n.heartbeat_period_s for n in self.nodes if n.heartbeat_period_s > 0), default=0.0)
        self._heartbeat_due = now + (period or 0.1)
        for node in self.nodes:
            if node.heartbeat_period_s > 0:
                self._send(cia.heartbeat_id(node.node_id), bytes([node.nmt_state]))

    def _check_consumers(self, now: float) -> None:
        """Each pass of the loop (at least once a period in a run): a drive whose consumer time
        (0x1016) passed since the master's last heartbeat sends its EMCY and reacts by 0x6007."""
        for node in self.nodes:
            consumer = node.consumer_heartbeat()
            if consumer and node.nmt_state == cia.OPERATIONAL:
                producer, timeout = consumer
                seen = self._consumer_seen.get(producer)
                if seen is not None and now - seen > timeout:
                    self.detections.saw("heartbeat_lost", self.k, node=node.node_id, producer=producer,
                                        lost_for_s=now - seen, consumer_time_s=timeout)
                    self.comm_error(node, CommError(cia.EMCY_HEARTBEAT, "heartbeat_lost", int((now - seen) * 1e6),
                                                    f"heartbeat of node {producer} lost for "
                                                    f"{1000 * (now - seen):.0f} ms"))
                    self._consumer_seen.pop(producer, None)

    def record(self) -> np.ndarray:
        return self.rows.rows()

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

Realtime over hostbus, the plant waits for its frames in C (sync_answer.py, src/sync_answer.c),
which answers the SYNC there and then, from the step ahead, before any Python runs, and holds
back the cyclic RPDOs for Python to handle after the TPDOs are out (before the SYNC, as before);
with an FMI 2 FMU it then steps the FMU exactly to the SYNC and ahead to the next, as above.
"""
from __future__ import annotations

import collections
import logging
import math
import struct
import time
from dataclasses import replace
from pathlib import Path

import can
import numpy as np

from hil.can import cia
from hil.can import schedule as cs
from hil.can.bus import open_bus, recv_spin
from hil.can.faults import wrap
from hil.config import ENCODER_RESOLUTION_M, BusConfig, RunConfig
from hil.drives import FMU_FORCE_CONSTANT
from hil.faults import Detections, Fault
from hil.record import PLANT_DTYPE, PlantRow, RecordWriter
from hil.rt.setup import helpers_off_loop_cpu
from hil.telemetry.publisher import RoleTelemetry

from .build import resolve_fmu
from .cia402 import State
from .drive import CommError, DriveNode
from .faults import PlantFaults
from .fmu import GantryFMU
from .sync_answer import for_plant

log = logging.getLogger("hil.plant")

SYNC_LEAD_S = 30e-6   # realtime: start polling this long before a SYNC is due
SYNC_LATE_S = 50e-6  # and poll until this long after, then block
MAX_SYNC_GAP_US = 1_000_000  # a longer gap between two SYNCs is a step of the wall clock
GRID_CREEP_S = 0.01e-6
IDLE_S = 0.05  # the longest the loop blocks without a frame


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
                       "syncs_missed": 0, "syncs_overtaken": 0, "syncs_answered_in_c": 0, "sync_answer_mismatch": 0, "rpdos_held_in_c": 0,
                       "fmu_stepped_in_c": 0, "fmu_step_mismatch": 0, "syncs_repeated": 0, "rpdo_outside_window": 0, "rpdo_deadline": 0,
                       "sync_timeout": 0}
        self.unknown_ids: set[int] = set()
        self.rows = RecordWriter(Path(cfg.out) / "plant.rec" if cfg.out else None, PLANT_DTYPE)
        self.k = 0  # cycle index the next SYNC opens
        self.n = 0  # rows recorded
        self._period_us = int(round(cfg.period * 1e6))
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
        self._experiment_set = cfg.experiment_set  # its disturbance, twice a cycle (on_sync, _arm_answer)
        self.fault_list = [Fault.from_dict(f) for f in cfg.faults]
        self.faults = PlantFaults(self.fault_list, cfg.period, on_event=self._event,
                                  axes=self.sim_drives.axes)
        self._outputs = None
        self._heartbeat_due = 0.0
        self._consumer_seen: dict[int, float] = {}
        self.was_operational = False
        self.telemetry = None
        self.publish = None
        self._late_events = 0
        self._answer = None  # realtime over hostbus: the SYNC answered in C (sync_answer.py)
        self._armed_for = None  # (cycle, statuswords, controlwords) the C answer is armed for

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
        if not BusConfig(**self.cfg.bus).in_process:
            self._answer = for_plant(self._bus, self.cfg, self._period_us, MAX_SYNC_GAP_US, self._resolution)
            if self._answer is not None and not self._answer.set_fmu(self._fmu, self._volts_per_code, self.cfg.period,
                                                                     GRID_CREEP_S):
                log.info("plant: the FMU is stepped in Python (FMI %s: C steps FMI 2 only)", self._fmu.fmi_version)
        if self.telemetry is None:
            helpers_off_loop_cpu(self.cfg, self.cfg.plant_cpu)
            self.telemetry = RoleTelemetry(self.cfg, "plant")
            self.publish = self.telemetry.push
        if self._realtime:
            warm_up(self.cfg)
        for node in self.nodes:
            self._send(cia.heartbeat_id(node.node_id), bytes([cia.BOOTUP]))

    def close(self) -> None:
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
            elif self._answer is not None and self._grid_s is not None:
                msg = self._wait_answered(idle)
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
                        backlog.append((queued.arbitration_id, queued.data, queued.timestamp, None))
                msg = (msg.arbitration_id, msg.data, msg.timestamp, None)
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

    def on_frame(self, cob_id: int, data, timestamp: float, answered=None) -> None:
        """A frame received at `timestamp`; `answered`: a SYNC's TPDOs already sent by the C
        answer (SyncAnswer.answer())."""
        if self._watch and self._realtime:
            # the time the frame came, before what it brings: a SYNC later than its timeout is
            # one lost, even when the loop reads it at once
            self.check_timers(int(timestamp * 1e6))
        if cob_id == cia.SYNC:
            self.on_sync(timestamp, data[0] if len(data) == 1 else None, answered)
        elif cob_id in self.rpdo_ids:
            self.on_rpdo(cob_id, data, timestamp)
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

    def on_rpdo(self, cob_id: int, data, timestamp: float | None = None) -> None:
        """An RPDO, received at `timestamp` (realtime; None: at the last SYNC)."""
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
        outside = node.rpdo_window(now_us)
        if outside is not None:  # not processed: the torque of the last one stays in force
            self.counts["rpdo_outside_window"] += 1
            if outside.reason:
                self.detections.saw(outside.what, self.k, node=node.node_id, after_sync_us=outside.info_us)
                log.warning("node %d: %s", node.node_id, outside.reason)
                self._emcy(node, outside.code, outside.info_us)
            return
        self.detections.cleared("rpdo_outside_window")
        if axis is None:  # one frame for both axes
            node.on_rpdo(controlword, torque)
        else:
            node.on_rpdo((controlword,), (torque,))
        if self._enabled:
            self._note_enabled()

    def on_sync(self, timestamp: float, counter: int | None = None, answered=None) -> None:
        """SYNC k: integrate the interval that just ended with the torque in force, latch the
        position at this SYNC and send it, then apply the torque received since the last SYNC.

        The SYNC's time on the drive's clock, in whole µs (0x1013's unit), is the latch time:
        lockstep takes k Ts (virtual time), realtime the SYNC's receive timestamp (kernel
        SO_TIMESTAMPNS on socketcan and hostbus). The FMU integrates exactly to it, so the
        position sent is the position at the time the TPDO says. `answered`: the TPDOs went out
        from the C answer (latch µs, enc_x, enc_y, read time, sent time), which latched as this
        does; counted in `sync_answer_mismatch` where it did not. Its last item, where C also
        stepped the FMU after the answer (sync_answer.CStep), replaces the FMU's steps here, and
        is checked against them (`fmu_step_mismatch`)."""
        t_read = time.time() if answered is None else answered[3]
        overtaken, self._overtaken = self._overtaken, False
        live = [n for n in self.nodes if n.nmt_state == cia.OPERATIONAL]
        if not live:
            self.counts["syncs_ignored"] += 1
            return
        k = self.k
        if counter is not None and live[0].values.get((cia.SYNC_COUNTER_OVERFLOW_VALUE, 0), 0) > 1:
            missed = cs.syncs_missed(k, counter)
            if self._realtime and self._last_sync_ts is not None:
                # the counter wraps every SYNC_COUNTER_OVERFLOW SYNCs (48 ms at 0.2 ms): a longer
                # stall of the master shows in the time since the last SYNC only
                gap = round((timestamp - self._last_sync_ts) / self.cfg.period) - 1
                missed += cs.SYNC_COUNTER_OVERFLOW * max(0, round((gap - missed) / cs.SYNC_COUNTER_OVERFLOW))
            if missed == cs.SYNC_COUNTER_OVERFLOW - 1 and k > 0:  # the last SYNC again (a duplicate)
                self.counts["syncs_repeated"] += 1
                self.detections.saw("sync_repeated", k, episode=False)
                return
            if missed:  # the counter says which cycle this SYNC opens
                self.counts["syncs_missed"] += missed
                self.detections.saw("sync_missed", k, episode=False, missed=missed)
                k += missed
        period = self.cfg.period
        # the SYNC period seen here, from receive timestamps (kernel SO_TIMESTAMPNS on socketcan)
        sync_period = timestamp - self._last_sync_ts if self._last_sync_ts is not None else 0.0
        self._last_sync_ts = timestamp
        if self.cfg.mode == "realtime":
            grid = timestamp - k * period
            # creeps 0.01 µs per SYNC (50 ppm) toward the SYNCs: follows a wall clock slewed slower
            self._grid_s = grid if self._grid_s is None else min(self._grid_s + GRID_CREEP_S, grid)
            t_us = int(round(timestamp * 1e6))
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
            dt = period  # lockstep: virtual time, the reference's step exactly
        self._sync_us = now_us = int(timestamp * 1e6) if self._realtime else latch_us
        if self._watch and not self._realtime:  # lockstep: the deadlines at this SYNC's time
            self.check_timers(now_us)
        for node in self.nodes:
            node.saw_sync(now_us)
        if self.faults:
            self.faults.at_sync(self, k)
        fmu = self._fmu
        spec, self._spec = self._spec, None
        stepped = None if answered is None else answered[5]
        if self._stepped_from is not None:  # 1: the interval since the last SYNC
            if spec is not None and latch_us - spec[0] > self._period_us:
                spec = None  # ticks were skipped: the FMU steps on to this SYNC exactly, not carried on
            if spec is not None:  # stepped ahead to the grid's time of this SYNC: from there to it
                self._outputs = self._extrapolated(spec, latch_us)
            else:
                fmu.set_inputs(*self._inputs)
                if not self._realtime:
                    fmu.do_step(dt)
                elif latch_us > self._fmu_us:  # (not after a SYNC earlier than the grid: it is there)
                    fmu.do_step((latch_us - self._fmu_us) * 1e-6)
                    self._fmu_us = latch_us
                self._outputs = fmu.read()
        self._stepped_from = latch_us
        self._latch_us = latch_us
        self._latch(k, latch_us)  # 2: what the drives measured at this SYNC, sent at once
        if overtaken:  # no TPDO: a newer SYNC is queued (realtime, a plant behind the grid)
            self.counts["syncs_overtaken"] += 1
            t_sent = None
        elif answered is not None:
            self.counts["syncs_answered_in_c"] += 1
            t_sent = answered[4]
            if answered[:3] != (latch_us, *self._enc):
                self.counts["sync_answer_mismatch"] += 1
                log.error("plant: cycle %d: the C answer latched %s, the plant %s", k, answered[:3], (latch_us, *self._enc))
        else:
            tpdo_node, frame, send = self._tpdo_node, self._tpdo_frames, self._bus.send
            for cob_id, data in self.profile.encode_tpdo(self._statuswords(), *self._enc, cs.sync_counter(k), latch_us):
                if tpdo_node[cob_id].nmt_state == cia.OPERATIONAL:
                    send(frame(cob_id, data))
            t_sent = time.time()
        if spec is not None and latch_us > spec[0]:  # the FMU exactly to this SYNC, the TPDO out
            if stepped is not None and stepped.exact is not None:
                self._outputs = stepped.exact
            else:
                fmu.do_step((latch_us - spec[0]) * 1e-6)
                self._outputs = fmu.read()
            self._fmu_us = latch_us
        enc_x, enc_y, x, y, vx, vy, fx, fy = self._outputs
        late = False  # 3: the torque received since the last SYNC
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
        tx, ty = self._applied_torque(0), self._applied_torque(1)
        d_x, d_y = self._experiment_set.disturbance(k, period)
        if self.faults:
            tx, ty = self.faults.torque(k, 0, tx), self.faults.torque(k, 1, ty)
            d_x, d_y = self.faults.disturbance(k, d_x, d_y)
        self._inputs = (tx * self._volts_per_code[0], ty * self._volts_per_code[1], d_x, d_y)
        for node in self.nodes:
            node.complete_quick_stop()
        self._note_enabled(k)
        if self._realtime and not self.faults and self._grid_s is not None:
            if stepped is not None:
                self._took_step_ahead(stepped, k)
            else:
                self._step_ahead(k + 1)
        n = self.n
        row = PlantRow(k=k, t=latch_us * 1e-6, enc_x=enc_x, enc_y=enc_y, x=x, y=y, vx=vx, vy=vy, force_x=fx,
                       force_y=fy, d_x=d_x, d_y=d_y, torque_x=tx, torque_y=ty, sync_period_s=sync_period,
                       sync_read_ns=int((t_read - timestamp) * 1e9), sync_to_tpdo_ns=-1 if t_sent is None else int((t_sent - timestamp) * 1e9),
                       rpdo_late=late)
        self.rows.append(row)
        self.n = n + 1
        if self.publish is not None:
            self.publish(row)
        self.k = k + 1

    def _wait_answered(self, idle: float) -> tuple | None:
        """Realtime over hostbus: wait for the next frames in C, which answers the SYNC when it
        comes if it may (sync_answer.py): the first frame (cob_id, data, receive time, the
        SYNC's answer or None), or None; the others go to the backlog, as in the Python path."""
        answer = self._answer
        self._arm_answer()
        now = time.time()
        due = self._grid_s + self.k * self.cfg.period
        # a plant that comes late polls on from where it is: blocked, it would pay a wake-up for
        # the SYNC (35-140 µs here), come later still, and never catch up
        frames = answer.wait(due - SYNC_LEAD_S, max(due, now) + SYNC_LATE_S, now + idle)
        if not frames:
            return None
        at = answer.sync_at
        if at >= 0 and self._armed_for is not None:  # the C answer disarms at every SYNC
            self._armed_for = (None, *self._armed_for[1:])
        self.counts["rpdos_held_in_c"] += max(at, 0)
        reply = answer.answer() if answer.answered else None
        items = [(c, d, t, reply if i == at else None) for i, (c, d, t) in enumerate(frames)]
        self._backlog.extend(items[1:])
        while answer.more and (queued := self._bus.recv(0.0)) is not None:
            self._backlog.append((queued.arbitration_id, queued.data, queued.timestamp, None))
        return items[0]

    def _arm_answer(self) -> None:
        """Arm the C answer for SYNC self.k where the plant has stepped ahead to it and every
        drive is operational, with its TPDOs as on_sync would encode them now and the RPDOs that
        may wait for it: in full once a cycle, then again only where a frame changed a
        statusword or a controlword in force."""
        answer, spec = self._answer, self._spec
        if spec is None or self._stepped_from is None or any(n.nmt_state != cia.OPERATIONAL for n in self.nodes):
            answer.disarm()
            self._armed_for = None
            return
        words = self._statuswords()
        controlwords = tuple(d.controlword for n in self.nodes for d in n.cia402)
        k = self.k
        armed = self._armed_for
        steps = answer.steps_fmu
        if steps:  # every pass: an RPDO handled here since the last one set a target
            (node_x, local_x), (node_y, local_y) = self.axis_node[0], self.axis_node[1]
            answer.set_targets(node_x.target_torque[local_x], node_y.target_torque[local_y])
        if armed is not None and armed == (k, words, controlwords):
            return
        if armed is None or armed[1] != words:
            answer.set_frames(self.profile, self.profile.encode_tpdo(words, 0, 0))
        if armed is None or armed[0] != k or armed[2] != controlwords:
            answer.set_holds(self._holds(), self.nodes[0].last_sync_us)
        if armed is None or armed[0] != k:
            answer.set_peers()
            counted = self.nodes[0].values.get((cia.SYNC_COUNTER_OVERFLOW_VALUE, 0), 0) > 1
            check = None
            if self._watch:
                check = min((t for t in (n.next_check_us() for n in self.nodes) if t is not None), default=None)
            echo = cs.sync_counter(k)
            answer.arm(echo if counted else -1, echo, self._t0_us, self._latch_us, spec, check)
        if steps and (armed is None or armed[0] != k or armed[1] != words):
            # C steps the FMU only while every axis applies its torque (CST, Operation Enabled)
            if all(w & cia.SW_DRIVE_FOLLOWS_COMMAND for w in words):
                limits = [node.torque_limits(local) for node, local in (self.axis_node[0], self.axis_node[1])]
                answer.arm_fmu(k, self._grid_s, self._experiment_set.disturbance(k, self.cfg.period),
                               *zip(*limits))
            else:
                answer.disarm_fmu()
        self._armed_for = (k, words, controlwords)

    def _holds(self) -> list[tuple]:
        """The RPDOs the C answer may hold back for the SYNC: those of a node whose axes are all
        in OPERATION ENABLED, while they repeat its controlwords in force (the cyclic case, where
        cia402 takes no transition)."""
        out = []
        size = self.profile.rpdo_struct.size
        for cob_id, (offsets, torques) in self.profile.rpdo_fields.items():
            node = self.by_id.get(cob_id - cia.RPDO1_BASE)
            if node is not None and all(d.state is State.OPERATION_ENABLED for d in node.cia402):
                out.append((cob_id, size, offsets, tuple(d.controlword for d in node.cia402), node.window_us,
                            torques, node.axes))
        return out

    # -- stepping ahead (realtime) ----------------------------------------------------------------
    def _step_ahead_to(self, k_next: int) -> tuple[int, int] | None:
        """(due µs, step µs) of the step ahead to the grid's time of SYNC k_next, the earliest it
        can come, or None where none is to be taken: the plant is behind (the work would only be
        added to its cycle), the next SYNC is queued already, or, answering in Python, its time
        has passed (answering in C, a late SYNC is still answered at once from the step ahead);
        that time is off by more than two periods (a step of the wall clock)."""
        due_s = self._grid_s + k_next * self.cfg.period
        if self._answer is None:
            if time.time() >= due_s:
                return None
        elif self._sync_queued():
            return None
        due_us = int(round(due_s * 1e6)) - self._t0_us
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

    def _took_step_ahead(self, stepped, k: int) -> None:
        """The FMU as C stepped it after answering SYNC k (sync_answer.CStep): the step ahead,
        checked against the one this plant would have taken, from the same grid, with the same
        inputs; where C did not step ahead and this plant would, it does."""
        want = self._step_ahead_to(k + 1)
        got = None if stepped.ahead is None else (stepped.ahead[0], stepped.ahead[2])
        if want != got or stepped.grid_s != self._grid_s or (got is not None and stepped.inputs != self._inputs):
            self.counts["fmu_step_mismatch"] += 1
            log.error("plant: cycle %d: C stepped the FMU ahead by %s from grid %r with inputs %s, the plant would by "
                      "%s from %r with %s", k, got, stepped.grid_s, stepped.inputs, want, self._grid_s, self._inputs)
        if stepped.ahead is None:
            if want is not None:
                self._step_ahead(k + 1)
            return
        self.counts["fmu_stepped_in_c"] += 1
        due_us, out, h_us = stepped.ahead
        self._spec = (due_us, out, self._outputs, h_us)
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
        enc_x, enc_y, x, y, vx, vy, fx, fy = out
        ax, ay = (vx - before[4]) / (h_us * 1e-6), (vy - before[5]) / (h_us * 1e-6)
        x, y = x + (vx + 0.5 * ax * e) * e, y + (vy + 0.5 * ay * e) * e
        res = self._resolution
        return (math.floor(x / res + 0.5), math.floor(y / res + 0.5), x, y, vx + ax * e, vy + ay * e, fx, fy)

    # -- helpers -------------------------------------------------------------------------------
    def _latch(self, k: int = 0, latch_us: int = 0) -> None:
        enc_x, enc_y, x, y, vx, vy = self._outputs[:6]
        enc, res = (enc_x, enc_y), self._resolution
        if self.faults:
            enc = (self.faults.encoder(0, enc_x), self.faults.encoder(1, enc_y))
        self._enc = enc
        for axis, (node, local) in self.axis_node.items():
            node.position[local] = enc[axis]
            node.velocity[local] = int(round((vx, vy)[axis] / res))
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
        return {"cycles": self.k, "counts": self.counts, "detections": self.detections.to_list(),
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

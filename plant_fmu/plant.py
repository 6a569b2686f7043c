"""The plant process: CiA 402 drive nodes around the gantry FMU, on one python-can bus.

On each SYNC, every operational node
1. latches position actual (0x6064): the encoder at the SYNC instant, as a drive samples it;
2. sends its TPDO (statusword + position actual) at once, so the controller computes while
3. the FMU advances one period with the target torque received during the previous cycle.
That is one period of transport delay, as on real drives, and exactly what `hil reference` models.
An RPDO that has not arrived by the next SYNC is a deadline miss: the previous torque is kept.

Lockstep mode advances the FMU by the nominal period; realtime mode by the time between the
SYNCs' receive timestamps, so timing jitter acts on the physics as it would on a machine.
"""
from __future__ import annotations

import logging
import struct
import time

import numpy as np

from hil import canopen_schedule as cs
from hil.bus import BusConfig, open_bus, recv_spin
from hil.config import RunConfig
from hil.record import PLANT_DTYPE
from hil.role import Telemetry, helpers_off_loop_cpu

from .drive import (BOOTUP, EMCY_HEARTBEAT, EMCY_PDO_LENGTH, NMT_START, OPERATIONAL,
                    STOPPED, DriveNode)

log = logging.getLogger("hil.plant")

SYNC_LEAD_S = 30e-6   # realtime: start polling this long before a SYNC is due
SYNC_LATE_S = 50e-6  # and poll until this long after, then block


class Plant:
    def __init__(self, cfg: RunConfig, bus=None, fmu=None, exit_on_stop: bool = True):
        self.cfg = cfg
        self.exit_on_stop = exit_on_stop
        self.fmu_path = None
        self.profile = cs.make_profile(cfg.profile, cfg.node_ids)
        if cfg.profile == "fd":
            self.nodes = [DriveNode(self.profile.node_ids[0], (0, 1))]
        else:
            self.nodes = [DriveNode(n, (a,)) for a, n in enumerate(self.profile.node_ids)]
        self.by_id = {n.node_id: n for n in self.nodes}
        self.axis_node = {}  # gantry axis -> (node, local axis)
        for node in self.nodes:
            for local, axis in enumerate(node.axes):
                self.axis_node[axis] = (node, local)
        self.sdo_rx = {cs.sdo_rx_id(n.node_id): n for n in self.nodes}
        self.rpdo_ids = set(self.profile.rpdo_cob_ids)
        self._cyclic_ids = self.rpdo_ids | {cs.SYNC}
        # what the plant itself sends: a transport that loops frames back (udp_multicast) returns them
        self.own_ids = set(self.profile.tpdo_cob_ids) | {
            f(n.node_id) for n in self.nodes for f in (cs.sdo_tx_id, cs.emcy_id, cs.heartbeat_id)}
        self.spin_s = cfg.poll_us * 1e-6
        self._bus = bus
        self._fmu = fmu
        self.stop_requested = False
        self.counts = {"late_rpdo": 0, "bad_length": 0, "unknown_cob_id": 0, "sdo_aborts": 0, "syncs_ignored": 0,
                       "syncs_missed": 0}
        self.unknown_ids: set[int] = set()
        self.rows = np.zeros(max(cfg.cycles, 1) + 16, PLANT_DTYPE)
        self.k = 0  # cycle index the next SYNC opens
        self.n = 0  # rows recorded
        self.t = 0.0
        self._rpdo_fresh = False
        self._last_sync_ts: float | None = None
        self._resolution = cfg.plant_parameter_values().get("encoder_resolution", 0.5e-6)
        self._outputs = None
        self._heartbeat_due = 0.0
        self._consumer_seen: dict[int, float] = {}
        self.was_operational = False
        self.telemetry = None
        self.publish = None
        self._late_events = 0

    # -- set-up --------------------------------------------------------------------------------
    def open(self) -> None:
        if self._fmu is None:
            from hil.reference import resolve_fmu

            from .fmu import GantryFMU

            self.fmu_path = resolve_fmu(self.cfg)
            self._fmu = GantryFMU(self.fmu_path, parameters=self.cfg.plant_parameter_values())
        if self._bus is None:
            # No kernel filters: a drive on a real bus sees every frame, and one it does not know
            # is logged, not silently dropped (its own transmissions never come back to it).
            self._bus = open_bus(BusConfig(**self.cfg.bus))
        self._outputs = self._fmu.read()
        self._latch()
        if self.telemetry is None:
            helpers_off_loop_cpu(self.cfg, self.cfg.plant_cpu)
            self.telemetry = Telemetry(self.cfg, "plant")
            self.publish = self.telemetry.push
        for node in self.nodes:
            self._send(cs.heartbeat_id(node.node_id), bytes([BOOTUP]))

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
        if self.cfg.bus.get("interface") == "virtual":
            self.spin_s = 0.0  # threads of one process: polling only fights for the GIL
        spin = 0.0
        anticipate = self.cfg.mode == "realtime" and self.cfg.bus.get("interface") != "virtual"
        period = self.cfg.period
        while not self.stop_requested:
            if anticipate and self._last_sync_ts is not None:
                # Realtime: sleep until just before the next SYNC is due, then poll for it. That
                # saves a wake-up (35-50 µs here) in the cycle's critical path, and costs only the
                # poll window of CPU, which the logger on the same core needs. The receive
                # timestamps are wall-clock (CLOCK_REALTIME) seconds.
                now = time.time()
                due = self._last_sync_ts + period
                if now < due - SYNC_LEAD_S:
                    msg = bus.recv(due - SYNC_LEAD_S - now)
                else:
                    msg = recv_spin(bus, 0.05, max(0.0, due + SYNC_LATE_S - now))
            else:
                msg = recv_spin(bus, 0.05, spin)
                # poll for the next frame of the cycle once the cycle is running; sleep otherwise
                spin = self.spin_s if msg is not None and msg.arbitration_id in self._cyclic_ids else 0.0
            if msg is not None:
                self.on_frame(msg.arbitration_id, msg.data, msg.timestamp)
            now = time.monotonic()
            if now >= self._heartbeat_due:
                self._heartbeats(now)
            if end is not None and now > end:
                raise TimeoutError(f"plant: no end of run within {timeout} s")
            if self.exit_on_stop and self.was_operational and all(n.nmt_state == STOPPED for n in self.nodes):
                break

    def on_frame(self, cob_id: int, data, timestamp: float) -> None:
        if cob_id == cs.SYNC:
            self.on_sync(timestamp, data[0] if len(data) == 1 else None)
        elif cob_id in self.rpdo_ids:
            self.on_rpdo(cob_id, data)
        elif cob_id in self.sdo_rx:
            node = self.sdo_rx[cob_id]
            before = len(node.sdo.aborts)
            reply = node.sdo.handle(bytes(data))
            if len(node.sdo.aborts) > before:
                self.counts["sdo_aborts"] += 1
                index, sub, code = node.sdo.aborts[-1]
                log.warning("node %d: SDO abort 0x%08X for 0x%04X sub %d", node.node_id, code, index, sub)
            if reply is not None:
                self._send(cs.sdo_tx_id(node.node_id), reply)
        elif cob_id == cs.NMT:
            self.on_nmt(data)
        elif cob_id in self.own_ids:
            return
        elif cs.HEARTBEAT_BASE < cob_id < cs.HEARTBEAT_BASE + 0x80:
            self._consumer_seen[cob_id - cs.HEARTBEAT_BASE] = time.monotonic()
        else:
            self.counts["unknown_cob_id"] += 1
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
                    self._send(cs.heartbeat_id(node.node_id), bytes([BOOTUP]))
                if command == NMT_START and node.nmt_state == OPERATIONAL:
                    self.was_operational = True
                    self._consumer_seen.clear()
                elif command == NMT_START:
                    self._emcy(node, 0x8200)

    def on_rpdo(self, cob_id: int, data) -> None:
        try:
            axis, controlword, torque = self.profile.decode_rpdo(cob_id, data)
        except cs.FrameError as exc:
            self.counts["bad_length"] += 1
            log.warning("plant: %s", exc)
            node = self.by_id.get(cob_id - cs.RPDO1_BASE) or self.nodes[0]
            self._emcy(node, EMCY_PDO_LENGTH)
            return
        if axis is None:  # one frame for both axes
            node = self.nodes[0]
            if node.nmt_state == OPERATIONAL:
                node.on_rpdo(controlword, torque)
        else:
            node, _ = self.axis_node[axis]
            if node.nmt_state == OPERATIONAL:
                node.on_rpdo((controlword,), (torque,))
        self._rpdo_fresh = True

    def on_sync(self, timestamp: float, counter: int | None = None) -> None:
        if not all(n.nmt_state == OPERATIONAL for n in self.nodes):
            self.counts["syncs_ignored"] += 1
            return
        k = self.k
        if counter is not None and self.nodes[0].values.get((0x1019, 0), 0) > 1:
            missed = cs.syncs_missed(k, counter)
            if missed:  # the counter says which cycle this SYNC opens
                self.counts["syncs_missed"] += missed
                k += missed
        # 1-2: latch and send what the drives measured at this SYNC
        for cob_id, data in self.profile.encode_tpdo(self._statuswords(), self._enc[0], self._enc[1]):
            self._send(cob_id, data)
        # 3: apply the torque of the previous cycle and advance the physics
        late = k > 0 and not self._rpdo_fresh
        if late:
            self.counts["late_rpdo"] += 1
            if self.publish is not None and self._late_events < 100:  # the rest are in the samples
                self._late_events += 1
                self.telemetry.event("late", frame="RPDO", cycle=k)
        self._rpdo_fresh = False
        period = self.cfg.period
        # the SYNC period seen here, from receive timestamps (kernel SO_TIMESTAMPNS on socketcan)
        sync_period = timestamp - self._last_sync_ts if self._last_sync_ts is not None else 0.0
        self._last_sync_ts = timestamp
        dt = period
        if self.cfg.mode == "realtime" and 0.0 < sync_period < 100 * period:  # else a clock step: keep the physics sane
            dt = sync_period
        tx, ty = self._applied_torque(0), self._applied_torque(1)
        d_x, d_y = self.cfg.experiment_set.disturbance(self.t)
        enc_x, enc_y, x, y, vx, vy, fx, fy = self._outputs
        fmu = self._fmu
        fmu.set_inputs(cs.torque_to_volts(tx), cs.torque_to_volts(ty), d_x, d_y)
        fmu.do_step(dt)
        n = self.n
        if n >= self.rows.size:
            self.rows = np.concatenate([self.rows, np.zeros(self.rows.size, PLANT_DTYPE)])
        row = (k, self.t, enc_x, enc_y, x, y, vx, vy, fx, fy, d_x, d_y, tx, ty, sync_period, late)
        self.rows[n] = row
        self.n = n + 1
        if self.publish is not None:
            self.publish(row)
        self.t += dt
        self.k = k + 1
        self._outputs = fmu.read()
        self._latch()

    # -- helpers -------------------------------------------------------------------------------
    def _latch(self) -> None:
        enc_x, enc_y, x, y, vx, vy = self._outputs[:6]
        self._enc = (enc_x, enc_y)
        res = self._resolution
        for axis, (node, local) in self.axis_node.items():
            node.position[local] = self._enc[axis]
            node.velocity[local] = int(round((vx, vy)[axis] / res))

    def _statuswords(self):
        words = [self.axis_node[a][0].statuswords()[self.axis_node[a][1]] for a in (0, 1)]
        return tuple(words)

    def _applied_torque(self, axis: int) -> int:
        node, local = self.axis_node[axis]
        return node.applied_torque(local)

    def _send(self, cob_id: int, data: bytes) -> None:
        import can

        self._bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False,
                                   is_fd=len(data) > 8, bitrate_switch=len(data) > 8))

    def _emcy(self, node: DriveNode, code: int) -> None:
        self._send(cs.emcy_id(node.node_id), struct.pack("<HB5x", code, node.values.get((0x1001, 0), 0)))

    def _heartbeats(self, now: float) -> None:
        period = min((n.heartbeat_period_s for n in self.nodes if n.heartbeat_period_s > 0), default=0.0)
        self._heartbeat_due = now + (period or 0.1)
        for node in self.nodes:
            if node.heartbeat_period_s > 0:
                self._send(cs.heartbeat_id(node.node_id), bytes([node.nmt_state]))
            consumer = node.consumer_heartbeat()
            if consumer and node.nmt_state == OPERATIONAL:
                producer, timeout = consumer
                seen = self._consumer_seen.get(producer)
                if seen is not None and now - seen > timeout:
                    log.error("node %d: heartbeat of node %d lost for %.0f ms: fault", node.node_id,
                              producer, 1000 * (now - seen))
                    node.fault(EMCY_HEARTBEAT)
                    self._emcy(node, EMCY_HEARTBEAT)
                    if self.telemetry is not None:
                        self.telemetry.event("fault", node=node.node_id, code=EMCY_HEARTBEAT,
                                             reason=f"heartbeat of node {producer} lost")
                    self._consumer_seen.pop(producer, None)

    def record(self) -> np.ndarray:
        return self.rows[: self.n]

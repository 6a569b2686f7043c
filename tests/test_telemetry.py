"""Telemetry over Zenoh (hil.telemetry, hil.logger, hil.report, hil.monitor).

Every session here is loopback only (tcp/127.0.0.1 on a port the kernel chooses, or a unix
socket under /tmp), with multicast scouting and gossip off; every test is bounded in time, closes
its sessions, removes the /dev/shm zenoh files it created and leaves no process behind.
"""
import json
import math
import os
import random
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from loopback import (
    DropOne,
    no_leftover_shm,  # noqa: F401 (an autouse fixture)
    wait_until,
)

from hil.config import RunConfig
from hil.errors import TelemetryError
from hil.experiments.reference import run_reference
from hil.indexes import compute_indexes
from hil.net import free_port
from hil.record import CONTROLLER_DTYPE, PLANT_DTYPE
from hil.telemetry.codec import TELEMETRY_DTYPES, cycles_key, decode_batch, encode_batch
from hil.telemetry.publisher import Publisher
from hil.telemetry.session import (
    client_config,
    loopback_session,
    remove_unix_socket,
    router_config,
    unix_endpoint,
    unix_socket_path,
)

ROOT = Path(__file__).resolve().parents[1]


# -- fixtures --------------------------------------------------------------------------------

@pytest.fixture
def endpoint():
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture(scope="module")
def reference():
    """10,000 realistic cycles (DCARC, circle, set 1, 2 s) split into the two roles' records."""
    cfg = RunConfig(controller="dcarc", contour="circle", set=1, duration=2.0)
    cycles = run_reference(cfg)
    c = np.zeros(cycles.size, CONTROLLER_DTYPE)
    p = np.zeros(cycles.size, PLANT_DTYPE)
    for name in CONTROLLER_DTYPE.names:
        if name in cycles.dtype.names:
            c[name] = cycles[name]
    for name in PLANT_DTYPE.names:
        if name in cycles.dtype.names:
            p[name] = cycles[name]
    p["torque_x"], p["torque_y"] = cycles["cmd_x"], cycles["cmd_y"]
    c["sync_ns"] = 10**12 + np.arange(cycles.size, dtype=np.int64) * 200_000 + (np.arange(cycles.size) % 7) * 300
    c["wake_ns"] = 4000 + (np.arange(cycles.size) % 11) * 500
    c["compute_ns"] = 30_000
    p["sync_period_s"] = cfg.period
    return cfg, cycles, c, p


def push_rows(pub, rows, pace_every=50, pace_s=0.0005):
    for i, row in enumerate(rows.tolist()):
        pub.push(row)
        if pace_every and (i + 1) % pace_every == 0:
            time.sleep(pace_s)


def nonlocal_sockets(pids) -> list[str]:
    """Lines of `ss -tunap` of these pids whose local address is not loopback."""
    out = subprocess.run(["ss", "-tunap"], capture_output=True, text=True, timeout=10).stdout
    bad = []
    for line in out.splitlines()[1:]:
        if not any(f"pid={pid}," in line for pid in pids):
            continue
        cols = line.split()
        local = cols[4]
        host = local.rsplit(":", 1)[0].strip("[]")
        if host.split("%")[0] not in ("127.0.0.1", "::1", "::ffff:127.0.0.1"):
            bad.append(line)
    return bad


def ss_lines(pids) -> list[str]:
    out = subprocess.run(["ss", "-tunap"], capture_output=True, text=True, timeout=10).stdout
    return [ln for ln in out.splitlines() if any(f"pid={pid}," in ln for pid in pids)]


needs_ss = pytest.mark.skipif(subprocess.run(["sh", "-c", "command -v ss"], capture_output=True).returncode,
                              reason="ss (iproute2) not installed")


# -- configuration and codec ------------------------------------------------------------------

def test_configs_stay_on_loopback():
    def get(cfg, key):
        return json.loads(cfg.get_json(key))

    tcp = f"tcp/127.0.0.1:{free_port()}"
    r = router_config([tcp, unix_endpoint("x y")])
    assert get(r, "mode") == "router"
    assert get(r, "scouting/multicast/enabled") is False
    assert get(r, "scouting/gossip/enabled") is False
    assert get(r, "listen/endpoints") == [tcp, "unixsock-stream//tmp/hil-x_y.sock"]
    assert get(r, "connect/endpoints") == []
    c = client_config([tcp])
    assert get(c, "mode") == "client" and get(c, "listen/endpoints") == []
    assert get(c, "scouting/multicast/enabled") is False and get(c, "scouting/gossip/enabled") is False
    for bad in ("tcp/0.0.0.0:7447", "tcp/192.168.1.2:7447", "udp/127.0.0.1:7447", "tcp/[::]:7447"):
        with pytest.raises(TelemetryError, match="endpoint"):
            router_config([bad])


def test_batch_roundtrip_and_errors():
    rows = np.zeros(3, TELEMETRY_DTYPES["plant"])
    rows["seq"] = [7, 8, 9]
    rows["x"] = [0.1, 0.2, 0.3]
    payload = encode_batch("plant", rows)
    assert len(payload) == 20 + 3 * 121
    role, got = decode_batch(payload)
    assert role == "plant" and np.array_equal(got, rows)
    assert TELEMETRY_DTYPES["controller"].itemsize == 194
    assert TELEMETRY_DTYPES["controller"].names[0] == "seq"
    assert TELEMETRY_DTYPES["controller"].names[1:] == CONTROLLER_DTYPE.names
    with pytest.raises(TelemetryError, match="magic"):
        decode_batch(b"XXXX" + payload[4:])
    with pytest.raises(TelemetryError, match="version 2"):  # the schema before the cycle's parts
        decode_batch(payload[:4] + struct.pack("<H", 2) + payload[6:])
    with pytest.raises(TelemetryError, match="size"):
        decode_batch(payload[:-1])
    with pytest.raises(TelemetryError, match="shorter"):
        decode_batch(payload[:10])
    with pytest.raises(TelemetryError, match="role code"):
        decode_batch(payload[:6] + b"\x05" + payload[7:])


# -- an outside subscriber, with only the documented schema ------------------------------------

# The layout exactly as the hil.telemetry docstring documents it (not imported from the bench).
DOC_HEADER = "<4sHBBIQ"
DOC_ROWS = {
    0: np.dtype([("seq", "<u8"), ("k", "<u4"), ("t", "<f8"), ("enc_x", "<i4"), ("enc_y", "<i4"),
                 ("cmd_x", "<i2"), ("cmd_y", "<i2"), ("u_x", "<f8"), ("u_y", "<f8"), ("xd", "<f8"),
                 ("yd", "<f8"), ("eps_c", "<f8"), ("eps_t", "<f8"), ("theta_hat", "<f8", (8,)),
                 ("sync_ns", "<i8"), ("wake_ns", "<i8"), ("compute_ns", "<i8"),
                 ("sync_to_rpdo_ns", "<i8"), ("tpdo_in_ns", "<i8"), ("tpdo_read_ns", "<i8"),
                 ("overrun", "u1"), ("held", "u1")]),
    1: np.dtype([("seq", "<u8"), ("k", "<u4"), ("t", "<f8"), ("enc_x", "<i4"), ("enc_y", "<i4"),
                 ("x", "<f8"), ("y", "<f8"), ("vx", "<f8"), ("vy", "<f8"), ("force_x", "<f8"),
                 ("force_y", "<f8"), ("d_x", "<f8"), ("d_y", "<f8"), ("torque_x", "<i2"),
                 ("torque_y", "<i2"), ("sync_period_s", "<f8"), ("sync_read_ns", "<i8"),
                 ("sync_to_tpdo_ns", "<i8"), ("rpdo_late", "u1")]),
}


def outside_config(mode, port, listen=False):
    key = "listen" if listen else "connect"
    return zenoh.Config.from_json5(json.dumps({
        "mode": mode, key: {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}))


@needs_ss
def test_an_outside_subscriber_decodes_the_documented_schema(reference):
    _, _, c, p = reference
    port = free_port()
    run_id = "ext-test"
    got = {0: [], 1: []}
    events, alive = [], []

    def on_cycles(sample):
        buf = sample.payload.to_bytes()
        magic, version, role, _, n, first = struct.unpack_from(DOC_HEADER, buf)
        assert magic == b"HILT" and version == 3
        assert len(buf) == struct.calcsize(DOC_HEADER) + n * DOC_ROWS[role].itemsize
        rows = np.frombuffer(buf, DOC_ROWS[role], count=n, offset=struct.calcsize(DOC_HEADER))
        assert rows["seq"][0] == first
        got[role].append(rows.copy())

    with zenoh.open(outside_config("router", port, listen=True)) as hub, \
            zenoh.open(outside_config("client", port)) as outside, \
            loopback_session("client", [f"tcp/127.0.0.1:{port}"]) as bench:
        subs = [outside.declare_subscriber(f"hil/{run_id}/*/cycles", on_cycles),
                outside.declare_subscriber(f"hil/{run_id}/events", lambda s: events.append(json.loads(s.payload.to_bytes()))),
                outside.liveliness().declare_subscriber(f"hil/{run_id}/alive/*",
                                                        lambda s: alive.append((str(s.key_expr), s.kind)), history=True)]
        pc = Publisher(bench, run_id, "controller", batch=50)
        pp = Publisher(bench, run_id, "plant", batch=50)
        pc.serve_info({"controller": "dcarc", "contour": "circle", "period": 0.0002})
        assert wait_until(lambda: len(alive) >= 2, 5)
        time.sleep(0.2)  # subscriptions propagate
        push_rows(pc, c[:1000])
        push_rows(pp, p[:1000])
        pc.event("end", cycles=1000)
        replies = [r.ok.payload.to_bytes() for r in outside.get(f"hil/{run_id}/info", timeout=2) if r.ok]
        assert wait_until(lambda: sum(a.size for a in got[0]) == 1000 and sum(a.size for a in got[1]) == 1000, 5)
        assert not nonlocal_sockets([os.getpid()]), ss_lines([os.getpid()])
        pc.close()
        pp.close()
        assert wait_until(lambda: sum(k == zenoh.SampleKind.DELETE for _, k in alive) == 2, 5)
        for s in subs:
            s.undeclare()
        del hub
    ctrl = np.concatenate(got[0])
    plant = np.concatenate(got[1])
    assert np.array_equal(ctrl["seq"], np.arange(1000)) and np.array_equal(plant["seq"], np.arange(1000))
    for name in CONTROLLER_DTYPE.names:
        np.testing.assert_array_equal(ctrl[name], c[name][:1000], err_msg=name)
    for name in PLANT_DTYPE.names:
        np.testing.assert_array_equal(plant[name], p[name][:1000], err_msg=name)
    assert {a for a, _ in alive} == {f"hil/{run_id}/alive/controller", f"hil/{run_id}/alive/plant"}
    end = [e for e in events if e["kind"] == "end"]
    assert end and end[0]["role"] == "controller" and end[0]["samples"] == 1000 and end[0]["cycles"] == 1000
    info = json.loads(replies[0])
    assert info["contour"] == "circle" and info["run_id"] == run_id and "started_unix_ns" in info


# -- the hot path ----------------------------------------------------------------------------

class StalledPut:
    """Stands in for the zenoh publisher: every put sleeps (a stalled network)."""

    def __init__(self, delay):
        self.delay, self.calls = delay, 0

    def put(self, payload):
        self.calls += 1
        time.sleep(self.delay)

    def undeclare(self):
        pass


def test_push_never_blocks_and_counts_drops(endpoint, reference):
    _, _, c, _ = reference
    rows = c.tolist()
    with loopback_session("router", [endpoint]) as hub, loopback_session("client", [endpoint]) as s:
        stalled = StalledPut(0.05)
        pub = Publisher(s, "stall", "controller", batch=50, max_pending=8, sink=stalled)
        took = np.empty(10_000)
        t0 = time.perf_counter()
        for i in range(10_000):
            t = time.perf_counter()
            pub.push(rows[i])
            took[i] = time.perf_counter() - t
        elapsed = time.perf_counter() - t0
        # A push that waited for the stalled sender would wait 50 ms for each of the ~190 batches
        # beyond the queue's 8: 9.5 s in all. Allowed: 2 s in all and 1 ms at p99, for a loaded VM.
        p99 = float(np.percentile(took, 99))
        assert elapsed < 2.0 and p99 < 1e-3, f"10,000 pushes took {elapsed:.2f} s, p99 {p99 * 1e3:.2f} ms"
        longest = float(took.max())
        assert pub.dropped_samples > 0 and pub.dropped_samples % 50 == 0
        assert pub.pushed_samples == 10_000
        print(f"\nstalled sender: 10,000 pushes in {elapsed * 1e3:.1f} ms (longest {longest * 1e6:.0f} µs), "
              f"dropped {pub.dropped_samples} samples")
        pub.close(timeout=1.0)
        assert stalled.calls > 0 and pub.stats()["sent_samples"] + pub.dropped_samples <= 10_000
        del hub


def test_push_cost(endpoint, reference):
    """push() cost over 20,000 calls with a live sender. The documented median is 1-2 µs; the
    bound is 10 µs, 5x that for a noisy shared VM. A push that published in the caller's thread
    (a zenoh put costs tens of µs at 5 kHz, docs/telemetry.md) fails it."""
    _, _, c, _ = reference
    rows = c.tolist() * 2
    with loopback_session("router", [endpoint]) as hub, loopback_session("client", [endpoint]) as s:
        received = [0]
        sub = hub.declare_subscriber("hil/cost/**", lambda smp: received.__setitem__(0, received[0] + 1))
        pub = Publisher(s, "cost", "controller", batch=50, max_pending=1024)
        time.sleep(0.2)
        ns = np.empty(20_000, np.int64)
        clock = time.perf_counter_ns
        for i in range(20_000):
            t0 = clock()
            pub.push(rows[i])
            ns[i] = clock() - t0
            if i % 50 == 49:
                time.sleep(0.0002)
        pub.close()
        sub.undeclare()
    p50, p99, mx = np.percentile(ns, 50) / 1e3, np.percentile(ns, 99) / 1e3, ns.max() / 1e3
    print(f"\npush(): median {p50:.2f} µs, p99 {p99:.2f} µs, max {mx:.1f} µs over 20,000 calls; "
          f"dropped {pub.dropped_samples}")
    assert p50 < 10.0


# -- the logger, in process ------------------------------------------------------------------

def _logged_run(tmp_path, endpoint, cfg, c, p, drop_batch=None):
    """c, p through two Publishers into a Logger; `drop_batch`: the controller's n-th batch is
    lost on its way (a DropOne sink), which the logger must count from the sequence numbers."""
    from hil.telemetry.logger import Logger

    out = tmp_path / "run"
    logger = Logger("e2e", out, cfg.to_dict(), listen=[endpoint]).start()
    try:
        with loopback_session("client", [endpoint]) as s:
            sink = None
            if drop_batch:
                sink = DropOne(s.declare_publisher(cycles_key("e2e", "controller"),
                                                   congestion_control=zenoh.CongestionControl.BLOCK), drop_batch)
            pc = Publisher(s, "e2e", "controller", batch=50, max_pending=512, sink=sink)
            pp = Publisher(s, "e2e", "plant", batch=50, max_pending=512)
            assert wait_until(lambda: logger.alive == {"controller", "plant"}, 5)
            time.sleep(0.2)
            t0 = time.perf_counter()
            for i, (rc, rp) in enumerate(zip(c.tolist(), p.tolist())):
                pc.push(rc)
                pp.push(rp)
                if i % 50 == 49:
                    time.sleep(0.0002)
            pc.event("end", cycles=int(c.size))
            pp.event("end", cycles=int(p.size))
            want = 2 * c.size - (50 if drop_batch else 0)
            assert wait_until(lambda: sum(logger.received_samples.values()) >= want, 10)
            elapsed = time.perf_counter() - t0
            reason = logger.wait(timeout=10)
            pc.close()
            pp.close()
    finally:
        logger.close()
    from hil.telemetry.report import write_report

    indexes = write_report(logger.path, out)
    return out, indexes, reason, elapsed, logger.stats()


def _close(a, b, path=""):
    if isinstance(a, dict):
        for k, v in a.items():
            if k == "config":
                continue
            _close(v, b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and not math.isnan(a):
        assert b == pytest.approx(a, rel=1e-9, abs=1e-300), path
    elif isinstance(a, float):
        assert b is None or math.isnan(b), path
    else:
        assert a == b, path


def test_logger_end_to_end(tmp_path, endpoint, reference):
    from dataclasses import replace

    cfg, cycles, c, p = reference
    cfg = replace(cfg, mode="realtime")  # the samples carry realtime-like SYNC times: judge them
    out, _indexes, reason, elapsed, stats = _logged_run(tmp_path, endpoint, cfg, c, p)
    assert "end of run" in reason
    assert (out / "recording.mcap").stat().st_size > 0
    for name in ("indexes.json", "report.md", "contour_xy.png", "contour_error.png", "commands.png", "theta_hat.png"):
        assert (out / name).is_file(), name
    on_disk = json.loads((out / "indexes.json").read_text())
    expected = compute_indexes(cycles, cfg.contour, cfg.to_dict())
    _close(expected, on_disk)
    assert on_disk["lost_samples"] == {"controller": 0, "plant": 0, "total": 0}
    assert on_disk["cycles"] == cycles.size == 10_000
    assert on_disk["timing"]["cycles"] == 10_000 and on_disk["timing"]["period_mean_us"] == pytest.approx(200.0, abs=0.01)
    assert on_disk["timing"]["valid"] is True and on_disk["outcome"] == "completed"
    assert on_disk["recording"]["complete"] is True
    print(f"\nend to end: 2 x {cycles.size} samples in {elapsed * 1e3:.0f} ms "
          f"({2 * cycles.size / elapsed:.0f} samples/s incl. pacing); logger queue high-water "
          f"{stats['queue_high_water']}")
    # the recording alone gives back the same rows
    from hil.telemetry.recording import read_recording

    rec = read_recording(out / "recording.mcap")
    from hil.record import merge_roles

    merged = merge_roles(rec.controller, rec.plant)
    for name in cycles.dtype.names:
        np.testing.assert_array_equal(merged[name], cycles[name], err_msg=name)
    assert {e["kind"] for e in rec.events} >= {"end", "alive", "logger_stats"}
    assert rec.info["contour"] == "circle"
    report = (out / "report.md").read_text()
    assert "εc,rms" in report and "lost samples" in report and "wake_p99_us" in report


def test_without_the_plots_extra_the_report_says_the_figures_were_not_drawn(tmp_path, endpoint, reference,
                                                                             monkeypatch):
    """A core install (no matplotlib): the indexes and report.md are written, no PNG, and the
    report names the extra; drawing a figure is a one-line MissingExtra, not an ImportError."""
    from hil.errors import MissingExtra
    from hil.plots import pyplot
    from hil.telemetry.report import write_report

    cfg, _cycles, c, p = reference
    out, with_plots, _, _, _ = _logged_run(tmp_path, endpoint, cfg, c[:2000], p[:2000])
    assert (out / "contour_xy.png").is_file()
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # what an absent package looks like to an import
    again = tmp_path / "core"
    idx = write_report(out / "recording.mcap", again)
    assert idx["cycles"] == with_plots["cycles"] == 2000 and not list(again.glob("*.png"))
    assert "not drawn: the 'plots' extra is not installed (pip install -e '.[plots]')" in (again / "report.md").read_text()
    with pytest.raises(MissingExtra, match=r"^drawing a figure needs the 'plots' extra \(matplotlib is not installed\)"):
        pyplot()


def test_logger_counts_a_dropped_batch(tmp_path, endpoint, reference):
    cfg, _cycles, c, p = reference
    _out, indexes, _reason, _, _ = _logged_run(tmp_path, endpoint, cfg, c[:3000], p[:3000], drop_batch=3)
    assert indexes["lost_samples"] == {"controller": 50, "plant": 0, "total": 50}
    assert indexes["cycles"] == 3000 - 50


# -- a killed logger leaves a readable file ---------------------------------------------------

@needs_ss
def test_killed_logger_leaves_a_readable_recording(tmp_path, reference):
    from hil.telemetry.recording import read_recording
    from hil.telemetry.report import write_report

    cfg, _, c, p = reference
    port = free_port()
    run_id = f"kill{random.randint(0, 10**6)}"
    unix_ep = unix_endpoint(run_id)
    sock_path = unix_socket_path(unix_ep)
    assert sock_path.startswith("/tmp/hil-")
    config_path = tmp_path / "config.json"
    config_path.write_text(cfg.to_json())
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "hil.telemetry.logger", "--run", run_id, "--out", str(out),
                             "--listen", f"tcp/127.0.0.1:{port}", unix_ep, "--config", str(config_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env,
                            start_new_session=True)
    try:
        ready = []
        reader = threading.Thread(target=lambda: ready.append(proc.stdout.readline()), daemon=True)
        reader.start()
        reader.join(30)
        assert ready and json.loads(ready[0])["event"] == "ready", (ready, proc.poll())
        with loopback_session("client", [unix_ep]) as s:
            pc = Publisher(s, run_id, "controller")
            pp = Publisher(s, run_id, "plant")
            time.sleep(0.3)
            t_end = time.monotonic() + 1.0
            i = 0
            rows_c, rows_p = c.tolist(), p.tolist()
            while time.monotonic() < t_end and i < c.size:  # about 5 kHz
                for _ in range(50):
                    pc.push(rows_c[i])
                    pp.push(rows_p[i])
                    i += 1
                time.sleep(0.01)
            pc.flush()
            pp.flush()
            bad = nonlocal_sockets([os.getpid(), proc.pid])
            lines = ss_lines([os.getpid(), proc.pid])
            assert lines and not bad, bad
            # wait until the file holds every sample (the logger flushes every 0.25 s), then kill
            def on_disk():
                try:
                    r = read_recording(out / "recording.mcap")
                except Exception:
                    return False
                return r.rows["controller"].size == i and r.rows["plant"].size == i
            assert wait_until(on_disk, 20, step=0.1), "the logger did not flush everything in 20 s"
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            pc.close()
            pp.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        proc.stdout.close()
        proc.stderr.close()
        remove_unix_socket(unix_ep)  # a SIGKILLed router leaves its socket and .lock
    assert not os.path.exists(sock_path) and not os.path.exists(sock_path + ".lock")
    assert proc.returncode == -signal.SIGKILL
    rec = read_recording(out / "recording.mcap")
    assert not rec.complete
    n_c, n_p = rec.rows["controller"].size, rec.rows["plant"].size
    assert n_c == i and n_p == i  # what was on disk before the kill is all still readable
    idx = write_report(out / "recording.mcap", tmp_path / "report")
    assert idx["cycles"] == min(n_c, n_p) and idx["recording"]["complete"] is False
    print(f"\nkilled logger: pushed {i} per role, recovered {n_c} controller / {n_p} plant samples")


# -- the monitor ------------------------------------------------------------------------------

def synthetic_state():
    from hil.telemetry.monitor import MonitorState

    st = MonitorState("r1")
    st.info = {"controller": "arc", "contour": "ellipse", "set": 2, "period": 0.0002}
    rows = np.zeros(1000, TELEMETRY_DTYPES["controller"])
    rows["seq"] = np.arange(1000)
    rows["t"] = rows["seq"] * 0.0002
    rows["eps_c"] = 2e-6
    rows["eps_c"][500] = -7e-6
    rows["u_x"], rows["u_y"] = 0.25, -0.5
    rows["theta_hat"] = np.arange(8) * 0.1
    rows["sync_ns"] = rows["seq"].astype(np.int64) * 200_000
    rows["sync_ns"][10] += 3000
    rows["wake_ns"] = 5000
    for i in range(10):
        st.update("controller", rows[i * 100:(i + 1) * 100], now=100.0 + i * 0.02)
    st.set_alive("controller", True)
    st.set_alive("plant", False)
    return st


def test_monitor_render_shows_the_figures():
    from rich.console import Console

    from hil.telemetry.monitor import render

    st = synthetic_state()
    f = st.figures(now=100.2)
    assert f["rate_hz"] == pytest.approx(900 / 0.18)
    assert f["ec_max_um"] == pytest.approx(7.0)
    assert f["wake_p99_us"] == pytest.approx(5.0) and f["period_us"] == pytest.approx(200.0, abs=0.01)
    assert f["period_jitter_max_us"] == pytest.approx(3.0)
    console = Console(record=True, width=140, color_system=None)
    console.print(render(st, now=100.2))
    text = console.export_text()
    for needle in ("εc", "alive", "gone", "θ̂", "u_x", "p50", "5000", "7.000", "+0.2500", "arc ellipse set 2", "r1",
                   "[samples/s]", "[µs]"):
        assert needle in text, needle


def test_monitor_finds_the_run_and_renders_frames(endpoint, reference):
    from hil.telemetry import monitor as monitor

    _, _, c, _ = reference
    with loopback_session("router", [endpoint]) as hub, loopback_session("client", [endpoint]) as s:
        pub = Publisher(s, "mon-run", "controller")
        pub.serve_info({"controller": "dcarc", "contour": "circle", "set": 1})
        time.sleep(0.2)
        assert monitor.discover_run(hub) == "mon-run"
        stop = threading.Event()

        def feed():
            rows = c.tolist()
            i = 0
            while not stop.is_set() and i < len(rows):
                for _ in range(50):
                    pub.push(rows[i])
                    i += 1
                time.sleep(0.01)

        t = threading.Thread(target=feed)
        t.start()
        try:
            with loopback_session("client", [endpoint]) as ms:
                m = monitor.Monitor(ms, "mon-run")
                assert wait_until(lambda: (m.poll(), m.state.samples["controller"] > 0)[1], 5)
                assert wait_until(lambda: m.state.alive.get("controller") is True, 5)
                m.close()
            import argparse

            args = argparse.Namespace(run_id=None, connect=[endpoint], frames=3, once=False, refresh=10)
            t0 = time.monotonic()
            assert monitor.run(args) == 0
            assert time.monotonic() - t0 < 10
        finally:
            stop.set()
            t.join(5)
            pub.close()
        del hub


# -- the logger as a process: it ends by itself ------------------------------------------------

def _start_logger(tmp_path, run_id, port, cfg):
    config_path = tmp_path / "config.json"
    config_path.write_text(cfg.to_json())
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "hil.telemetry.logger", "--run", run_id, "--out", str(tmp_path / "run"),
                             "--listen", f"tcp/127.0.0.1:{port}", "--config", str(config_path), "--timeout", "60"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env,
                            start_new_session=True)
    lines = []

    def read():
        for line in proc.stdout:
            lines.append(line)

    threading.Thread(target=read, daemon=True).start()
    assert wait_until(lambda: lines or proc.poll() is not None, 30)
    assert lines and json.loads(lines[0])["event"] == "ready", (lines, proc.poll(), proc.stderr.read())
    return proc, lines


def _reap(proc):
    if proc.poll() is None:
        proc.kill()
    proc.wait(10)
    proc.stdout.close()
    proc.stderr.close()


def test_logger_process_ends_after_the_end_events(tmp_path, reference):
    cfg, _cycles, c, p = reference
    port = free_port()
    proc, lines = _start_logger(tmp_path, "proc-end", port, cfg)
    try:
        with loopback_session("client", [f"tcp/127.0.0.1:{port}"]) as s:
            pc = Publisher(s, "proc-end", "controller")
            pp = Publisher(s, "proc-end", "plant")
            time.sleep(0.3)
            for i, (rc, rp) in enumerate(zip(c[:2000].tolist(), p[:2000].tolist())):
                pc.push(rc)
                pp.push(rp)
                if i % 50 == 49:
                    time.sleep(0.002)
            pc.event("end")
            pp.event("end")
            t0 = time.monotonic()
            proc.wait(20)
            took = time.monotonic() - t0
            pc.close()
            pp.close()
    finally:
        _reap(proc)
    assert proc.returncode == 0, proc.stderr
    done = json.loads(lines[-1])
    assert done["event"] == "done" and done["lost_samples"]["total"] == 0
    assert Path(done["indexes"]).is_file() and Path(done["report"]).is_file() and len(done["plots"]) == 4
    idx = json.loads(Path(done["indexes"]).read_text())
    assert idx["cycles"] == 2000 and idx["recording"]["complete"]
    print(f"\nlogger process: exited {took:.2f} s after the end events (report included)")


def test_logger_process_stops_cleanly_on_sigterm(tmp_path, reference):
    from hil.telemetry.recording import read_recording

    cfg, _, c, _p = reference
    port = free_port()
    proc, _lines = _start_logger(tmp_path, "proc-term", port, cfg)
    try:
        with loopback_session("client", [f"tcp/127.0.0.1:{port}"]) as s:
            pc = Publisher(s, "proc-term", "controller")
            time.sleep(0.3)
            push_rows(pc, c[:500], pace_s=0.002)
            pc.flush()
            time.sleep(0.2)
            proc.send_signal(signal.SIGTERM)
            proc.wait(20)
            pc.close()
    finally:
        _reap(proc)
    assert proc.returncode == 0
    rec = read_recording(tmp_path / "run" / "recording.mcap")
    assert rec.complete and rec.rows["controller"].size == 500
    assert "SIGTERM" in rec.logger_stats()["end_reason"]


def test_a_dead_publisher_ends_the_recording(tmp_path, endpoint, reference):
    """A role whose liveliness token goes without an end event (it died) ends the run."""
    from hil.telemetry.logger import Logger

    _, _, c, _ = reference
    logger = Logger("dead", tmp_path / "run", {"contour": "circle", "period": 0.0002}, listen=[endpoint]).start()
    try:
        with loopback_session("client", [endpoint]) as s:
            pc = Publisher(s, "dead", "controller")
            assert wait_until(lambda: "controller" in logger.alive, 5)
            push_rows(pc, c[:200])
            pc.flush()
            pc.close()  # token gone, no end event
        reason = logger.wait(timeout=10)
    finally:
        logger.close()
    assert "controller" in reason and "died" in reason


def test_reader_tolerates_a_file_cut_anywhere(tmp_path, endpoint, reference):
    """A recording cut anywhere (a killed logger) reads as a prefix of the whole; the indexes
    recomputed from it equal those of the same prefix of the cycles. A file cut before the
    bench's channels were written is no recording of ours, and says so."""
    from hil.errors import RecordingError
    from hil.telemetry.recording import read_recording
    from hil.telemetry.report import write_report

    cfg, cycles, c, p = reference
    out, _, _, _, _ = _logged_run(tmp_path, endpoint, cfg, c[:2000], p[:2000])
    data = (out / "recording.mcap").read_bytes()
    full = read_recording(out / "recording.mcap")
    assert full.complete and full.rows["controller"].size == 2000
    counts, refused, compared = [], 0, 0
    for cut in [0, 5, 8, 40, 300, *np.linspace(400, len(data) - 1, 15).astype(int)]:
        path = tmp_path / f"cut{cut}.mcap"
        path.write_bytes(data[:cut])
        try:
            rec = read_recording(path)
        except RecordingError as exc:
            assert "not an MCAP file" in str(exc) or "not a recording of this bench" in str(exc)
            assert not counts, f"cut at {cut} refused after a shorter cut was read"
            refused += 1
            continue
        assert not rec.complete
        counts.append(rec.rows["controller"].size)
        # what it returns is a prefix of the full recording
        n = rec.rows["controller"].size
        assert np.array_equal(rec.rows["controller"], full.rows["controller"][:n])
        n_cycles = min(n, rec.rows["plant"].size)
        if n_cycles >= 100:
            idx = write_report(path, tmp_path / f"report{cut}")
            want = compute_indexes(cycles[:n_cycles], cfg.contour, cfg.to_dict())
            assert idx["cycles"] == n_cycles
            for key in ("ec_rms_um", "ec_max_um", "true_ec_rms_um", "true_ec_max_um"):
                assert idx[key] == pytest.approx(want[key], rel=1e-9), (cut, key)
            assert idx["u_rms_V"] == pytest.approx(want["u_rms_V"], rel=1e-9)
            compared += 1
    assert counts == sorted(counts) and counts[-1] > 0
    assert refused >= 2 and compared >= 5, (refused, compared)


def test_report_refuses_what_is_not_a_recording_and_writes_nothing(tmp_path, endpoint, capsys):
    from mcap.writer import Writer

    from hil.cli import main
    from hil.telemetry.logger import Logger

    text = tmp_path / "passwd"
    text.write_text("root:x:0:0:root:/root:/bin/bash\n")
    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        ch = w.register_channel("/tf", "json", sid)
        w.add_message(ch, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    empty_dir = tmp_path / "empty"
    Logger("nothing", empty_dir, {"contour": "circle"}, listen=[endpoint]).start().close()
    empty = empty_dir / "recording.mcap"
    for path, why in ((text, "not an MCAP file"), (foreign, "not a recording of this bench"),
                      (empty, "holds no complete cycle")):
        before = sorted(p.name for p in path.parent.iterdir())
        rc = main(["report", str(path)])
        err = capsys.readouterr().err
        assert rc == 2 and why in err and str(path) in err, err
        assert sorted(p.name for p in path.parent.iterdir()) == before  # nothing written


def test_the_logger_waits_a_moment_for_an_end_event_behind_a_liveliness_loss():
    """Liveliness travels ahead of data: the plant's token may vanish before its end event
    arrives. After the controller's end, the logger gives that event END_EVENT_GRACE_S before it
    ends on "plant left"; a role gone mid-run without an end event is reported as died."""
    from hil.telemetry.logger import END_EVENT_GRACE_S, end_of_run

    now = 100.0
    both = {"controller", "plant"}

    def ended(end_seen, gone):
        return end_of_run(now, end_seen=end_seen, gone=gone, ever_alive=both, idle_end_s=1.0)

    assert ended({"controller": now}, {"plant": now}) is None  # the plant's end event may still come
    assert ended({"controller": now, "plant": now}, {"plant": now}) == "end of run (controller and plant end events)"
    assert ended({"controller": now}, {"plant": now - END_EVENT_GRACE_S - 0.01}) == \
        "end of run (controller end event, plant left)"
    assert ended({}, {"plant": now - 1.0}).startswith("plant left without an end event")
    assert ended({}, {"plant": now}) is None  # gone a moment ago: its end event may still come
    assert end_of_run(now, end_seen={}, gone={}, ever_alive=both, idle_end_s=1.0, stop_reason="SIGTERM") == "SIGTERM"


# -- a role started beside its hub ------------------------------------------------------------

def _connect_as_the_hub_comes_up(endpoint: str, before=lambda: None) -> tuple[list, float]:
    """A role's session opened while, 0.5 s later, `before()` runs and a hub starts at `endpoint`:
    (the hub, closed by now, if it started; how long the role waited for it [s])."""
    from hil.telemetry.session import open_client_when_up, open_session

    hub: list = []

    def start():
        before()
        hub.append(open_session("router", [endpoint]))

    later = threading.Timer(0.5, start)
    t0 = time.monotonic()
    later.start()
    try:
        with open_client_when_up([endpoint], wait_s=10.0):
            waited = time.monotonic() - t0
    finally:
        later.join()
        for h in hub:
            h.close()
    return hub, waited


def test_a_role_started_before_its_hub_connects_once_the_hub_is_up(endpoint):
    """`hil run` starts the plant beside the logger: the role's session is tried again until the
    hub listens. Nothing listening for longer than the wait is the usual one-line error, and it
    comes after the wait, not before."""
    from hil.telemetry.session import open_client_when_up

    hub, waited = _connect_as_the_hub_comes_up(endpoint)
    assert hub and waited >= 0.5, waited  # it did wait for the hub, and got in
    t0 = time.monotonic()
    with pytest.raises(TelemetryError, match="no telemetry hub"):
        open_client_when_up([endpoint], wait_s=0.3)
    assert time.monotonic() - t0 >= 0.3


def test_a_hub_that_listens_before_it_serves_is_waited_for(endpoint):
    """A hub's socket may listen before the hub takes sessions: the role tries again rather than
    take it for a refusal. Here a plain socket listens for 0.5 s, then the hub takes its place."""
    import socket

    host, port = endpoint.partition("/")[2].rsplit(":", 1)
    plain = socket.socket()
    plain.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    plain.bind((host, int(port)))
    plain.listen()
    try:
        hub, waited = _connect_as_the_hub_comes_up(endpoint, before=plain.close)
    finally:
        plain.close()
    assert hub and 0.5 <= waited < 5.0, waited


@pytest.mark.parametrize("cpus", [2, 1])
def test_figures_drawn_beside_each_other_are_all_there_and_a_failed_one_is_not_listed(tmp_path, capfd, monkeypatch,
                                                                                      cpus):
    """draw_figures draws the last figure in a forked child beside the others when it has a second
    CPU (in this process with one): every file is written and listed in order; one that draws
    nothing, or fails (its traceback on stderr), is not listed, and the rest are drawn."""
    from hil.plots import draw_figures

    if cpus == 1:
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})
    else:
        assert len(os.sched_getaffinity(0)) >= 2, "this test needs a machine of two CPUs or more"

    def writes(name):
        return lambda: (tmp_path / name).write_text(str(os.getpid()))

    def fails():
        raise RuntimeError("a figure failed")

    assert draw_figures([("a", writes("a")), ("b", writes("b")), ("c", writes("c"))]) == ["a", "b", "c"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "c"]
    pids = {name: int((tmp_path / name).read_text()) for name in "abc"}
    assert pids["a"] == pids["b"] == os.getpid()
    assert (pids["c"] != os.getpid()) == (cpus == 2)  # drawn in the child
    assert draw_figures([("a", writes("a")), ("nothing", lambda: False)]) == ["a"]
    capfd.readouterr()
    assert draw_figures([("broken", fails), ("a", writes("a")), ("broken too", fails)]) == ["a"]
    err = capfd.readouterr().err
    assert err.count("RuntimeError: a figure failed") == 2, err

"""Only a run's own roles may write into its recording (issue 17).

An intruder on the hub -- a plain zenoh client -- puts forged batches and a fake ``end`` event and
declares the roles' liveliness tokens. The logger checks what it records (hil.telemetry.logger),
and with credentials the hub refuses the intruder outright (hil.telemetry.auth): zenoh's usrpwd
authentication and access control, measured here with the installed eclipse-zenoh.

Every session is on loopback (tcp/127.0.0.1 on a port the kernel chooses, or unix sockets in private
directories); every test is bounded in time, closes its sessions, and removes the temp
directories, namespaces and /dev/shm files it made, also on failure.
"""
import json
import math
import os
import stat
import struct
import subprocess
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh
from loopback import (
    DropOne,
    no_leftover_shm,  # noqa: F401 (an autouse fixture)
    wait_until,
)

from hil.config import BusConfig, RunConfig
from hil.errors import TelemetryError
from hil.experiments.reference import run_reference
from hil.net import free_port
from hil.record import CONTROLLER_DTYPE, PLANT_DTYPE
from hil.telemetry import auth
from hil.telemetry.codec import (
    HEADER,
    MAGIC,
    SCHEMA_VERSION,
    TELEMETRY_DTYPES,
    alive_key,
    cycles_key,
    decode_batch,
    encode_batch,
    events_key,
    info_key,
)
from hil.telemetry.hub import open_hub
from hil.telemetry.logger import Logger, Rejected, check_batch
from hil.telemetry.publisher import Publisher, RoleTelemetry
from hil.telemetry.recording import read_recording
from hil.telemetry.report import write_report
from hil.telemetry.session import open_session, unix_socket_path

ROOT = Path(__file__).resolve().parents[1]
needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="udp_multicast runs in a private network namespace, "
                                                          "which needs root")


# -- fixtures and helpers --------------------------------------------------------------------

@pytest.fixture(scope="module")
def reference():
    """2,500 realistic cycles (DCARC, circle, set 1, 0.5 s) split into the two roles' records."""
    cfg = RunConfig(controller="dcarc", contour="circle", set=1, duration=0.5)
    cycles = run_reference(cfg)
    c = np.zeros(cycles.size, CONTROLLER_DTYPE)
    p = np.zeros(cycles.size, PLANT_DTYPE)
    for rows in (c, p):
        for name in rows.dtype.names:
            if name in cycles.dtype.names:
                rows[name] = cycles[name]
    p["torque_x"], p["torque_y"] = cycles["cmd_x"], cycles["cmd_y"]
    p["sync_period_s"] = cfg.period
    return cfg, c, p


def batch(role, first, n=50, **values):
    """An encoded batch of `role` with seq first..first+n-1 (the other fields zero or `values`)."""
    rows = np.zeros(n, TELEMETRY_DTYPES[role])
    rows["seq"] = np.arange(first, first + n)
    for k, v in values.items():
        rows[k] = v
    return encode_batch(role, rows)


def find_tokens(session, run_id):
    """The liveliness tokens of a run that liveliness queries find. A query now and then finds
    none or only some, for up to half a second after another session joined the router (an open
    single router does it too), so: the union of up to 20 queries, until both roles' are in it."""
    found: set[str] = set()
    for _ in range(20):
        found |= {str(r.ok.key_expr) for r in session.liveliness().get(f"hil/{run_id}/alive/*", timeout=2) if r.ok}
        if {alive_key(run_id, "controller"), alive_key(run_id, "plant")} <= found:
            break
        time.sleep(0.15)
    return sorted(found)


def anonymous(endpoint, mode="client"):
    """A plain zenoh session as any local user could open one: no credentials."""
    return zenoh.open(zenoh.Config.from_json5(json.dumps({
        "mode": mode, "connect": {"endpoints": [endpoint]}, "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}})))


def put(session, key, payload):
    """An intruder's put that zenoh does not drop under congestion (a put's default is DROP: on a
    slow CI machine the last two of 30 forgeries, the 70 KB event among them, never arrived)."""
    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


# What an intruder sends: (key role, payload) and events, with the reason the logger gives.
def forged_batches(n_recorded):
    good_plant = batch("plant", n_recorded)
    cut = batch("controller", n_recorded)[:-1]
    gappy = bytearray(batch("controller", n_recorded))
    struct.pack_into("<Q", gappy, HEADER.size + 2 * TELEMETRY_DTYPES["controller"].itemsize, 10**6)
    reserved = bytearray(batch("controller", n_recorded))
    reserved[7] = 1
    return [
        ("controller", MAGIC + bytes(range(200)), "batch/version"),            # a valid magic, then junk
        ("controller", b"\x00junk" * 40, "batch/magic"),                          # plain junk
        ("plant", MAGIC + b"\xff" * 7, "batch/short"),
        ("controller", MAGIC + struct.pack("<H", 9) + bytes(14), "batch/version"),
        ("controller", good_plant, "batch/role"),                     # a plant batch on the controller's key
        ("controller", cut, "batch/size"),
        ("controller", bytes(gappy), "batch/seq"),
        ("controller", bytes(reserved), "batch/header"),
        ("plant", HEADER.pack(MAGIC, SCHEMA_VERSION, 1, 0, 0, n_recorded), "batch/empty"),
        ("controller", batch("controller", 0, eps_c=1.0), "batch/overlap"),    # a rewind with forged values
        ("plant", batch("plant", n_recorded - 25, x=1.0), "batch/overlap"),    # overlaps the last batch
        ("controller", batch("controller", 10**9), "batch/seq_range"),
        ("intruder", batch("controller", n_recorded), "batch/key"),
    ]


def forged_events(n_recorded):
    return [
        ({"kind": "end", "role": "controller"}, "event/field"),                          # the incident's
        ({"kind": "end", "role": "plant"}, "event/field"),
        ({"kind": "end", "role": "plant", "wall_ns": time.time_ns(), "samples": 0}, "event/samples"),
        ({"kind": "end", "role": "controller", "wall_ns": 1, "samples": 10**12}, "event/samples"),
        ({"kind": "end", "role": "controller", "wall_ns": "now", "samples": n_recorded}, "event/field"),
        ({"kind": "end", "role": "controller", "wall_ns": 1, "samples": True}, "event/field"),
        ({"kind": "end", "role": "controller", "wall_ns": 1, "samples": n_recorded, "cycles": "all"},
         "event/field"),
        ({"kind": "end", "role": "intruder", "wall_ns": 1, "samples": n_recorded}, "event/role"),
        ({"kind": "logger_stats", "role": "logger", "wall_ns": 1}, "event/kind"),
        ({"kind": 7, "role": "plant"}, "event/kind"),
        (["end", "controller"], "event/json"),
        (b"\xff not json", "event/json"),
        ({"kind": "late", "role": "plant", "wall_ns": 1, "samples": n_recorded, "pad": "x" * 70_000},
         "event/size"),
    ]


def send_forgeries(session, run_id, n_recorded):
    """Everything an intruder tries; returns the reasons the logger should count."""
    want: dict[str, int] = {}
    for key_role, payload, reason in forged_batches(n_recorded):
        put(session, cycles_key(run_id, key_role), payload)
        want[reason] = want.get(reason, 0) + 1
    for ev, reason in forged_events(n_recorded):
        put(session, events_key(run_id), ev if isinstance(ev, bytes) else json.dumps(ev).encode())
        want[reason] = want.get(reason, 0) + 1
    put(session, info_key(run_id), b'{"contour": "ellipse"}')
    want["key"] = 1
    return want


def logged_run(out, run_id, cfg, c, p, listen, *, roles_connect=None, credentials=None, ready=None,
               during=None, drop_batch=None, controller_end=None):
    """c, p through two Publishers into a Logger (in this process) that listens on `listen`.
    `ready(logger)` runs before the first sample, `during(logger)` half-way (an intruder).
    Returns (indexes, logger stats); checks that no private directory of the logger is left."""
    logger = Logger(run_id, out, cfg.to_dict(), listen=listen, credentials=credentials).start()
    relay_dir = logger.relay_dir
    sessions = []
    try:
        creds = auth.load_credentials(credentials, run_id) if credentials else None
        for role in ("controller", "plant"):
            settings = auth.client_settings(creds, role) if creds else None
            sessions.append(open_session("client", roles_connect or listen[:1], settings=settings))
        sink = None
        if drop_batch:
            sink = DropOne(sessions[0].declare_publisher(cycles_key(run_id, "controller")), drop_batch)
        pc = Publisher(sessions[0], run_id, "controller", max_pending=512, sink=sink)
        pp = Publisher(sessions[1], run_id, "plant", max_pending=512)
        pc.serve_info(cfg.to_dict())
        assert wait_until(lambda: logger.alive == {"controller", "plant"}, 10)
        if ready:
            ready(logger)
        time.sleep(0.2)
        half = c.size // 2
        for lo, hi in ((0, half), (half, c.size)):
            for i, (rc, rp) in enumerate(zip(c[lo:hi].tolist(), p[lo:hi].tolist())):
                pc.push(rc)
                pp.push(rp)
                if i % 50 == 49:
                    time.sleep(0.0005)
            if lo == 0:
                assert pc.flush() and pp.flush()
                want = 2 * half - (50 if drop_batch and drop_batch * 50 <= half else 0)
                assert wait_until(lambda: sum(logger.received_samples.values()) >= want, 10)  # noqa: B023 - run at once
                if during:
                    during(logger)
        pc.event("end", cycles=controller_end if controller_end is not None else pc.pushed_samples)
        pp.event("end", cycles=pp.pushed_samples)
        reason = logger.wait(timeout=20)
        pc.close()
        pp.close()
        assert wait_until(lambda: not logger.alive, 5)  # their `gone` events are in the recording
    finally:
        for s in sessions:
            s.close()
        stats = logger.close()
    assert relay_dir is None or not relay_dir.exists()
    assert reason == "end of run (controller and plant end events)", reason
    return write_report(logger.path, out), stats


# ("recording", "events") counts the logger's own liveliness events too, and a role's `gone` may
# come after the end of a `hil run`'s recording; tests compare the roles' events instead. A loop
# in C has its own share of its core each run
VOLATILE = {("recording", "path"), ("recording", "queue_high_water"), ("recording", "logger_memory"),
            ("recording", "events"), ("bus", "netns"), ("config",), ("rejected",),
            ("loops", "controller", "cpu_share"), ("loops", "plant", "cpu_share")}


def role_events(path: Path) -> list[tuple[str, str]]:
    """(kind, role) of each of the roles' events in a recording (not the logger's own), sorted:
    what two identical runs share (an end event's sample count, a detection in the end phase and
    the wall times are the run's own)."""
    return sorted((e["kind"], e["role"]) for e in read_recording(path).events
                  if e.get("source") != "logger" and e["role"] != "logger" and e["kind"] not in ("detected", "late"))


def comparable(idx, prefix=()):
    """indexes.json as {path: value}, without what differs between two identical runs (paths,
    queue depth, the logger's memory, the namespace's name)."""
    if prefix in VOLATILE:
        return {}
    if prefix == ("recording", "end_events"):  # the roles' end events race each other
        idx = sorted(idx)
    if isinstance(idx, dict):
        return {k: v for key, val in idx.items() for k, v in comparable(val, (*prefix, key)).items()}
    if isinstance(idx, list):
        return {k: v for i, val in enumerate(idx) for k, v in comparable(val, (*prefix, i)).items()} or {prefix: "[]"}
    return {prefix: "nan" if isinstance(idx, float) and math.isnan(idx) else idx}


def assert_same_indexes(a, b):
    a, b = comparable(a), comparable(b)
    diff = {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b), key=str) if a.get(k) != b.get(k)}
    assert not diff, diff
    assert len(a) > 50


# -- what the logger checks -------------------------------------------------------------------

def test_forged_batches_are_rejected_and_counted(tmp_path, reference):
    """An open hub (no credentials): the intruder's batches reach the logger, which records none
    of them. The recording is exactly the roles' samples, the indexes equal those of the same run
    without the intruder, and `rejected` counts every forgery by reason."""
    cfg, c, p = reference
    n = c.size // 2
    clean, _ = logged_run(tmp_path / "clean", "forge", cfg, c, p, [f"tcp/127.0.0.1:{free_port()}"])
    want = {}

    def intrude(logger):
        ep = logger.endpoints[0]
        with anonymous(ep) as s:
            want.update(send_forgeries(s, "forge", n))
            t = s.liveliness().declare_token(alive_key("forge", "intruder"))
            assert wait_until(lambda: sum(logger.rejected.values()) >= sum(want.values()) + 1, 10), \
                (logger.rejected, want)
            t.undeclare()
            time.sleep(0.1)
        assert logger.end_condition() is None  # the old logger ended on {"kind": "end", ...}

    idx, stats = logged_run(tmp_path / "intruded", "forge", cfg, c, p, [f"tcp/127.0.0.1:{free_port()}"],
                            during=intrude)
    want["token/role"] = 2  # the intruder's token came and went
    assert stats["rejected"] == {"total": sum(want.values()), "by_reason": dict(sorted(want.items()))}
    assert idx["rejected"] == stats["rejected"]
    assert clean["rejected"] == {"total": 0, "by_reason": {}}
    assert idx["lost_samples"] == {"controller": 0, "plant": 0, "total": 0}
    assert idx["cycles"] == c.size and idx["recording"]["end_check"]["ok"] is True
    rec = read_recording(tmp_path / "intruded" / "recording.mcap")
    for role, src in (("controller", c), ("plant", p)):
        rows = rec.rows[role]
        assert np.array_equal(rows["seq"], np.arange(src.size)), role
        for name in src.dtype.names:
            np.testing.assert_array_equal(rows[name], src[name], err_msg=f"{role}.{name}")
    assert not [e for e in rec.events if e.get("role") not in ("controller", "plant", "logger")]
    assert_same_indexes(clean, idx)
    assert role_events(tmp_path / "clean" / "recording.mcap") == role_events(tmp_path / "intruded" / "recording.mcap")
    # The old logger checked only what decode_batch checks: it would have recorded these.
    for key_role, payload, reason in forged_batches(n):
        if reason in ("batch/role", "batch/seq", "batch/header", "batch/key", "batch/overlap", "batch/seq_range"):
            decode_batch(payload)
        if reason not in ("batch/overlap", "batch/seq_range"):  # those two need the role's stream
            with pytest.raises(Rejected) as exc:
                check_batch(key_role, payload)
            assert exc.value.reason == reason


def test_a_gap_is_a_loss_and_the_end_count_is_checked(tmp_path, reference):
    """A batch lost on its way is a gap (lost samples, as before); each role's end event gives its
    sample count, which the logger checks against what it recorded; a controller end event whose
    cycles differ from its samples is reported too."""
    cfg, c, p = reference
    idx, stats = logged_run(tmp_path / "run", "gap", cfg, c[:1000], p[:1000], [f"tcp/127.0.0.1:{free_port()}"],
                            drop_batch=3, controller_end=1007)
    assert idx["lost_samples"] == {"controller": 50, "plant": 0, "total": 50}
    check = idx["recording"]["end_check"]
    assert check == stats["end_check"]
    assert check["ok"] is False and check["plant"] == {"recorded": 1000, "end_event": True, "samples": 1000,
                                                       "cycles": 1000, "ok": True}
    ctl = check["controller"]
    assert ctl["recorded"] == 950 and ctl["samples"] == 1000 and ctl["cycles"] == 1007 and not ctl["ok"]
    assert "says 1000 samples, 950 were recorded" in ctl["mismatch"] and "1007 cycles" in ctl["mismatch"]
    assert stats["live_gaps"] == {"controller": 50, "plant": 0} and idx["rejected"]["total"] == 0


def test_rejections_are_logged_with_key_and_reason_then_only_counted(tmp_path, caplog):
    port = free_port()
    logger = Logger("logs", tmp_path, {"duration": 1.0, "period": 0.0002}, listen=[f"tcp/127.0.0.1:{port}"]).start()
    try:
        with anonymous(f"tcp/127.0.0.1:{port}") as s, caplog.at_level("WARNING", "hil.telemetry.logger"):
            time.sleep(0.3)
            for _ in range(10):
                put(s, cycles_key("logs", "plant"), b"junk" * 10)
            assert wait_until(lambda: logger.rejected.get("batch/magic") == 10, 5)
    finally:
        logger.close()
    lines = [r.getMessage() for r in caplog.records if "rejected" in r.getMessage()]
    assert len(lines) == 3 and all("batch/magic on hil/logs/plant/cycles" in ln for ln in lines), lines
    assert "only counted" in lines[-1]


def test_without_credentials_the_checks_alone_cannot_stop_a_careful_forger(tmp_path, reference):
    """Why the hub needs zenoh's authentication: on an open hub, a forger who sends the role's next
    batch and an end event with the right count passes every check, and the run ends early. With
    credentials the same forgeries are refused by the hub (the next test)."""
    cfg, c, p = reference
    port = free_port()
    logger = Logger("careful", tmp_path, cfg.to_dict(), listen=[f"tcp/127.0.0.1:{port}"]).start()
    try:
        with open_session("client", [f"tcp/127.0.0.1:{port}"]) as s, anonymous(f"tcp/127.0.0.1:{port}") as intruder:
            pc = Publisher(s, "careful", "controller")
            pp = Publisher(s, "careful", "plant")
            assert wait_until(lambda: logger.alive == {"controller", "plant"}, 10)
            for rc, rp in zip(c[:500].tolist(), p[:500].tolist()):
                pc.push(rc)
                pp.push(rp)
            assert pc.flush() and pp.flush()
            assert wait_until(lambda: sum(logger.received_samples.values()) == 1000, 10)
            for role in ("controller", "plant"):
                put(intruder, cycles_key("careful", role), batch(role, 500))
                put(intruder, events_key("careful"), json.dumps({"kind": "end", "role": role, "wall_ns": time.time_ns(),
                                                                "samples": 550}).encode())
            reason = logger.wait(timeout=10)
            pc.close()
            pp.close()
    finally:
        logger.close()
    assert reason == "end of run (controller and plant end events)" and logger.rejected == {}
    assert logger.received_samples == {"controller": 550, "plant": 550}  # 50 of them forged


# -- zenoh's authentication and access control ------------------------------------------------

@pytest.fixture
def secure_hub():
    """A private directory with the run's credentials, a hub socket and a public tcp endpoint."""
    d = auth.private_dir()
    try:
        yield {"dir": d, "credentials": auth.make_credentials("secure", d), "hub": auth.hub_endpoint(d),
               "public": f"tcp/127.0.0.1:{free_port()}"}
    finally:
        auth.remove_private_dir(d)


def test_credentials_are_private(secure_hub):
    path = secure_hub["credentials"]
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and stat.S_IMODE(secure_hub["dir"].stat().st_mode) == 0o700
    creds = auth.load_credentials(path, "secure")
    assert set(creds.users) == {"controller", "plant", "logger"}
    assert len({pw for _, pw in creds.users.values()}) == 3
    with pytest.raises(TelemetryError, match="for run 'secure', not 'other'"):
        auth.load_credentials(path, "other")
    os.chmod(path, 0o644)
    with pytest.raises(TelemetryError, match="chmod 600"):
        auth.load_credentials(path)
    os.chmod(path, 0o600)
    os.chmod(secure_hub["dir"], 0o755)
    with pytest.raises(TelemetryError, match="mode 0700"):
        Logger("secure", secure_hub["dir"] / "out", listen=[secure_hub["public"], secure_hub["hub"]],
               credentials=path).start()
    os.chmod(secure_hub["dir"], 0o700)
    with pytest.raises(TelemetryError, match="unix-socket endpoint"):
        Logger("secure", secure_hub["dir"] / "out", listen=[secure_hub["public"]], credentials=path).start()


def test_a_killed_hub_leaves_nothing_once_its_starter_removes_the_roles_directory(secure_hub):
    """The hub's relay (its private socket to the public side) lives in the directory of the
    roles' socket, which `hil run` made and removes: a hub killed before its own cleanup leaves
    no directory of its own behind."""
    hub = open_hub("secure", [secure_hub["public"], secure_hub["hub"]], secure_hub["credentials"])
    relay = hub.relay_dir
    try:
        assert relay.parent == secure_hub["dir"] and (relay / "relay.sock").exists()
        assert stat.S_IMODE(relay.stat().st_mode) == 0o700
    finally:
        hub.session.close()
        hub.relay.close()  # as a kill would: the relay's directory is not removed by the hub
    auth.remove_private_dir(secure_hub["dir"])
    assert not relay.exists()


def test_the_hub_refuses_the_intruder_and_serves_readers(tmp_path, reference, secure_hub):
    """With credentials, an unauthenticated client gets read access only: its batches, fake end
    events, liveliness tokens and queryable never reach the logger (rejected stays 0), nor another
    reader; without credentials nobody gets onto the roles' socket; a role's user cannot publish
    the other role's stream. A reader without credentials sees the whole run."""
    cfg, c, p = reference
    n = c.size // 2
    hub, public, creds = secure_hub["hub"], secure_hub["public"], secure_hub["credentials"]
    clean, _ = logged_run(tmp_path / "clean", "secure", cfg, c, p, [public, hub], roles_connect=[hub],
                          credentials=creds)
    seen = {"batches": [], "events": [], "tokens": set()}
    reader, subs, tried = [], [], {}

    def subscribe(logger):
        reader.append(anonymous(public))
        r = reader[0]
        subs.extend([r.declare_subscriber("hil/secure/*/cycles", lambda s: seen["batches"].append(
                         (str(s.key_expr), s.payload.to_bytes()))),
                     r.declare_subscriber(events_key("secure"), lambda s: seen["events"].append(
                         json.loads(s.payload.to_bytes()))),
                     r.liveliness().declare_subscriber("hil/secure/alive/*", lambda s: seen["tokens"].add(
                         str(s.key_expr)), history=True)])

    def intrude(logger):
        for mode in ("client", "peer", "router"):
            with anonymous(public, mode) as s:
                send_forgeries(s, "secure", n)
                # and what passes every check of the logger: the next batch, an end with the right count
                put(s, cycles_key("secure", "controller"), batch("controller", n))
                put(s, events_key("secure"), json.dumps({"kind": "end", "role": "controller",
                                                       "wall_ns": time.time_ns(), "samples": n}).encode())
                tokens = [s.liveliness().declare_token(alive_key("secure", r)) for r in ("controller", "plant", "x")]
                q = s.declare_queryable(info_key("secure"), lambda query: query.reply(info_key("secure"), b"{}"))
                time.sleep(0.3)
                r = reader[0]
                tried[mode] = find_tokens(r, "secure")
                tried[mode + " info"] = [x.ok.payload.to_bytes() for x in r.get(info_key("secure"), timeout=2) if x.ok]
                q.undeclare()
                for t in tokens:
                    t.undeclare()
        for user in (None, ("hil-controller", "wrong"), ("nobody", "x")):
            settings = ({"transport/auth/usrpwd/user": user[0], "transport/auth/usrpwd/password": user[1]}
                        if user else None)
            with pytest.raises(TelemetryError, match="no telemetry hub"):
                open_session("client", [hub], settings=settings).close()
        with open_session("client", [hub], settings=auth.client_settings(auth.load_credentials(creds), "plant")) as s:
            put(s, cycles_key("secure", "controller"), batch("controller", n))
            t = s.liveliness().declare_token(alive_key("secure", "controller"))
            time.sleep(0.3)
            t.undeclare()
        time.sleep(0.3)
        assert sum(logger.rejected.values()) == 0, logger.rejected
        assert logger.end_condition() is None

    try:
        idx, stats = logged_run(tmp_path / "intruded", "secure", cfg, c, p, [public, hub], roles_connect=[hub],
                                credentials=creds, ready=subscribe, during=intrude)
    finally:
        for s in subs:
            s.undeclare()
        for r in reader:
            r.close()
    assert stats["access"] == "authenticated" and stats["rejected"] == {"total": 0, "by_reason": {}}
    assert idx["rejected"]["total"] == 0 and idx["lost_samples"]["total"] == 0 and idx["cycles"] == c.size
    assert_same_indexes(clean, idx)
    assert role_events(tmp_path / "clean" / "recording.mcap") == role_events(tmp_path / "intruded" / "recording.mcap")
    for mode in ("client", "peer", "router"):
        assert sorted(tried[mode]) == [alive_key("secure", "controller"), alive_key("secure", "plant")], tried
        assert len(tried[mode + " info"]) == 1 and json.loads(tried[mode + " info"][0])["contour"] == "circle"
    # the reader saw the run, and nothing forged: every batch passes the checks, in order, once
    assert seen["tokens"] == {alive_key("secure", "controller"), alive_key("secure", "plant")}
    for role, src in (("controller", c), ("plant", p)):
        got = [check_batch(role, b) for k, b in seen["batches"] if k == cycles_key("secure", role)]
        assert np.array_equal(np.concatenate(got)["seq"], np.arange(src.size)), role
    assert len(seen["batches"]) == 2 * c.size // 50
    ends = [e for e in seen["events"] if e["kind"] == "end"]
    assert sorted((e["role"], e["samples"]) for e in ends) == [("controller", c.size), ("plant", p.size)]


def test_role_telemetry_logs_in_and_hil_monitor_reads_without(tmp_path, secure_hub, monkeypatch):
    """RoleTelemetry takes the credentials from the run configuration (or, for a role started by
    hand, HIL_TELEMETRY_CREDENTIALS); with none it cannot join an authenticated hub. `hil
    monitor`'s Monitor, with no credentials, follows the run on the public endpoint."""
    from hil.telemetry import monitor

    hub, public, creds = secure_hub["hub"], secure_hub["public"], str(secure_hub["credentials"])
    cfg = RunConfig(run_id="secure", telemetry_connect=[hub], duration=1.0)
    logger = Logger("secure", tmp_path, cfg.to_dict(), listen=[public, hub], credentials=creds).start()
    try:
        with pytest.raises(TelemetryError, match="no telemetry hub"):
            RoleTelemetry(cfg, "plant")
        tel = RoleTelemetry(replace(cfg, telemetry_credentials=creds), "controller")
        monkeypatch.setenv(auth.CREDENTIALS_ENV, creds)
        tel2 = RoleTelemetry(cfg, "plant")
        assert wait_until(lambda: logger.alive == {"controller", "plant"}, 10)
        with open_session("client", [public]) as ms:
            m = monitor.Monitor(ms, "secure")
            time.sleep(0.3)
            row = np.zeros(1, CONTROLLER_DTYPE).tolist()[0]
            for _ in range(100):
                tel.push(row)
            assert tel.pub.flush()
            assert wait_until(lambda: (m.poll(), m.state.samples["controller"] == 100)[1], 5)
            assert wait_until(lambda: (m.poll(), m.state.alive.get("plant") is True)[1], 5)
            m.close()
        tel.event("end", cycles=100)
        tel2.event("end", cycles=0)
        tel.close()
        tel2.close()
        assert "end of run" in logger.wait(timeout=10)
    finally:
        logger.close()
    assert logger.received_samples["controller"] == 100 and logger.rejected == {}
    assert logger.end_check()["ok"] is True


def test_compose_uses_the_same_zenoh_configuration(tmp_path):
    """docker-compose.yml runs zenohd with compose/hub.json5 and compose/relay.json5, which are
    what hil.telemetry.auth generates (the settings the logger gives its routers); the files load
    in this zenoh and, with this machine's endpoints and dictionary, work as documented."""
    files = auth.zenohd_configs()
    for name, text in files.items():
        assert (ROOT / "compose" / name).read_text() == text, f"compose/{name} is stale: regenerate it"
    services = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]
    assert services["zenoh"]["command"][:2] == ["-c", "/etc/hil/hub.json5"]
    assert services["zenoh-public"]["command"][:2] == ["-c", "/etc/hil/relay.json5"]
    assert "./compose:/etc/hil:ro" in services["zenoh"]["volumes"]
    assert services["credentials"]["command"][:3] == ["python", "-m", "hil.telemetry.auth"]
    assert services["logger"]["command"][-2:] == ["--credentials", "/run/hil/credentials.json"]
    for role in ("plant", "controller"):
        assert services[role]["environment"][auth.CREDENTIALS_ENV] == "/run/hil/credentials.json"
    assert json.loads(files["hub.json5"].split("\n", 2)[2])["access_control"] == auth.hub_access_control("compose")
    # the same files, on this machine: the credentials CLI, then both routers
    d = auth.private_dir()
    try:
        assert auth.main(["--run", "compose", "--out", str(d)]) == 0
        creds = auth.load_credentials(d / "credentials.json", "compose")
        public, upstream = f"tcp/127.0.0.1:{free_port()}", auth.relay_upstream(d)
        relay_cfg = zenoh.Config.from_file(str(ROOT / "compose" / "relay.json5"))
        relay_cfg.insert_json5("listen/endpoints", json.dumps([public, upstream]))
        hub_cfg = zenoh.Config.from_file(str(ROOT / "compose" / "hub.json5"))
        hub_cfg.insert_json5("listen/endpoints", json.dumps([auth.hub_endpoint(d)]))
        hub_cfg.insert_json5("connect/endpoints", json.dumps([upstream]))
        hub_cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(d / "users.txt")))
        got = []
        with zenoh.open(relay_cfg), zenoh.open(hub_cfg) as hub:
            sub = hub.declare_subscriber("hil/compose/**", lambda s: got.append(s.payload.to_bytes()))
            # the compose logger: a client of the hub, logged in as "logger"
            logger = Logger("compose", tmp_path / "compose", {"duration": 1.0, "period": 0.0002},
                            connect=[auth.hub_endpoint(d)], credentials=d / "credentials.json").start()
            try:
                login, hub_ep = auth.client_settings(creds, "controller"), auth.hub_endpoint(d)
                with open_session("client", [hub_ep], settings=login) as ctl, anonymous(public) as intruder:
                    time.sleep(0.3)
                    put(intruder, cycles_key("compose", "controller"), batch("controller", 0))
                    ctl.put(cycles_key("compose", "controller"), batch("controller", 0, k=7))
                    ctl.put(cycles_key("compose", "plant"), batch("plant", 0))
                    assert wait_until(lambda: got and logger.received_samples["controller"], 5)
                    time.sleep(0.3)
            finally:
                logger.close()
            sub.undeclare()
        assert got == [batch("controller", 0, k=7)]
        assert logger.received_samples == {"controller": 50, "plant": 0} and logger.access == "authenticated"
    finally:
        auth.remove_private_dir(d)


# -- a real `hil run` -------------------------------------------------------------------------

class Intruder:
    """During a `hil run`: a reader without credentials, and an intruder that keeps forging."""

    def __init__(self, run_id: str, public: str):
        self.run_id, self.public = run_id, public
        self.stop = threading.Event()
        self.seen = {"batches": [], "events": [], "tokens": set()}
        self.checks: dict = {}
        self.errors: list[str] = []
        self.thread: threading.Thread | None = None
        self.credentials_dir: Path | None = None

    def start(self, procs):
        self.thread = threading.Thread(target=self._run, args=(procs,), daemon=True)
        self.thread.start()

    def _run(self, procs):
        try:
            self._go(procs)
        except BaseException as exc:  # reported by the test
            self.errors.append(f"{type(exc).__name__}: {exc}")

    def _go(self, procs):
        rid, seen = self.run_id, self.seen
        with anonymous(self.public) as reader, anonymous(self.public) as intruder:
            subs = [reader.declare_subscriber(f"hil/{rid}/*/cycles", lambda s: seen["batches"].append(
                        (str(s.key_expr), s.payload.to_bytes()))),
                    reader.declare_subscriber(events_key(rid), lambda s: seen["events"].append(
                        json.loads(s.payload.to_bytes()))),
                    reader.liveliness().declare_subscriber(f"hil/{rid}/alive/*", lambda s: seen["tokens"].add(
                        str(s.key_expr)), history=True)]
            tokens = [intruder.liveliness().declare_token(alive_key(rid, r)) for r in ("controller", "plant")]
            # the sockets are looked at once the reader listens: a lockstep run in C may be over
            # within a second of its start
            logger_pid = procs["logger"].pid
            self.checks["tcp"] = _listening_cmd(["ss", "-tlnpH"], logger_pid)
            self.checks["udp"] = _listening_cmd(["ss", "-ulnpH"], logger_pid)
            self.checks["unix"] = _listening_cmd(["ss", "-xlpH"], logger_pid)
            paths = [ln.split()[4] for ln in self.checks["unix"]]
            self.checks["unix_modes"] = {p: (stat.S_IMODE(os.stat(p).st_mode),
                                             stat.S_IMODE(os.stat(os.path.dirname(p)).st_mode),
                                             os.stat(os.path.dirname(p)).st_uid) for p in paths}
            self.checks["other_user"] = {p: connect_as_nobody(p) for p in paths}
            rounds = 0
            while not self.stop.is_set():
                n = 100 * rounds
                for role in ("controller", "plant"):
                    put(intruder, cycles_key(rid, role), MAGIC + os.urandom(300))
                    put(intruder, cycles_key(rid, role), os.urandom(300))
                    put(intruder, cycles_key(rid, role), batch(role, n))
                    put(intruder, events_key(rid), json.dumps({"kind": "end", "role": role}).encode())
                    put(intruder, events_key(rid), json.dumps({"kind": "end", "role": role, "wall_ns": time.time_ns(),
                                                              "samples": n}).encode())
                rounds += 1
                if rounds == 5:
                    self.checks["tokens_seen_by_reader"] = find_tokens(reader, rid)
                self.stop.wait(0.05)
            self.checks["rounds"] = rounds
            for t in tokens:
                t.undeclare()
            for s in subs:
                s.undeclare()


CONNECT = """
import socket, sys
s = socket.socket(socket.AF_UNIX)
try:
    s.connect(sys.argv[1])
    print("connected")
except OSError as exc:
    print(type(exc).__name__)
"""


def connect_as_nobody(path: str) -> str:
    """What another user gets when connecting to the unix socket `path` (the system python, run
    as `nobody`)."""
    out = subprocess.run(["/usr/bin/python3", "-c", CONNECT, path], user="nobody", cwd="/",
                         capture_output=True, text=True, timeout=20)
    return (out.stdout + out.stderr).strip()


def _listening_cmd(argv, pid):
    out = subprocess.run(argv, capture_output=True, text=True, timeout=10).stdout
    return [ln for ln in out.splitlines() if f"pid={pid}," in ln]


def _hil_run(out: Path, port: int, on_start=None):
    from hil.experiments import run as hilrun

    cfg = RunConfig(duration=3.0, telemetry_hub=f"tcp/127.0.0.1:{port}")
    cfg, busload = hilrun.prepare(cfg, BusConfig(), BusConfig.parse("udp_multicast"))
    return cfg, hilrun.run(cfg, out, busload, on_start=on_start)


def namespaces():
    return set(subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split())


@needs_root
def test_hil_run_with_an_intruder_records_the_whole_run(tmp_path):
    """Two identical lockstep `hil run`s over udp_multicast; during the second an unauthenticated
    client on the run's hub keeps putting garbage batches, fake end events and the roles'
    liveliness tokens. The second recording is complete and its indexes equal the first's; the
    hub refused every attempt (nothing reached the logger); a reader without credentials saw the
    whole run. The logger listens on loopback and on unix sockets in a 0700 directory only."""
    port = free_port()
    clean_cfg, clean = _hil_run(tmp_path / "clean", port)
    intruder = None

    def on_start(procs):
        nonlocal intruder
        cfg = json.loads((tmp_path / "intruded" / "config.json").read_text())
        intruder = Intruder(cfg["run_id"], cfg["telemetry_hub"])
        intruder.credentials_dir = Path(cfg["telemetry_credentials"]).parent
        intruder.start(procs)

    try:
        cfg, idx = _hil_run(tmp_path / "intruded", port, on_start=on_start)
    finally:
        if intruder is not None:
            intruder.stop.set()
            intruder.thread.join(10)
    assert intruder is not None and not intruder.thread.is_alive()
    assert not intruder.errors, intruder.errors
    n = cfg.cycles
    assert clean["cycles"] == idx["cycles"] == n == 15_000
    assert idx["lost_samples"] == {"controller": 0, "plant": 0, "total": 0}
    assert idx["recording"]["samples"]["controller"] == n and idx["recording"]["end_check"]["ok"] is True
    assert idx["recording"]["end_reason"] == "end of run (controller and plant end events)"
    assert idx["rejected"] == {"total": 0, "by_reason": {}} and idx["recording"]["access"] == "authenticated"
    assert_same_indexes(clean, idx)
    assert role_events(tmp_path / "clean" / "recording.mcap") == role_events(tmp_path / "intruded" / "recording.mcap")
    rec = read_recording(tmp_path / "intruded" / "recording.mcap")
    assert np.array_equal(rec.rows["controller"]["seq"], np.arange(n))
    assert np.array_equal(rec.rows["controller"]["k"], np.arange(n))
    # the intruder was busy, and got nowhere
    checks = intruder.checks
    assert checks["rounds"] >= 10, checks
    assert checks["tokens_seen_by_reader"] == [alive_key(cfg.run_id, "controller"), alive_key(cfg.run_id, "plant")]
    seen = intruder.seen
    assert seen["tokens"] == {alive_key(cfg.run_id, "controller"), alive_key(cfg.run_id, "plant")}
    got = {r: [check_batch(r, b) for k, b in seen["batches"] if k == cycles_key(cfg.run_id, r)]
           for r in ("controller", "plant")}
    assert len(seen["batches"]) == sum(len(v) for v in got.values())  # nothing forged among them
    assert got["controller"], "the reader without credentials got no controller batch"
    ctl = np.concatenate(got["controller"])["seq"]
    assert np.array_equal(ctl, np.arange(ctl[0], n)), "the reader missed or repeated samples"
    ends = dict((e["role"], e["samples"]) for e in seen["events"] if e["kind"] == "end")
    # the plant also answers the end phase's SYNCs: the Shutdown goes out after the first and the
    # drive confirms it at the next (a lost frame would cost one more)
    assert ends["controller"] == n and n + 1 <= ends["plant"] <= n + 3, ends
    # nothing listens beyond loopback; the hub's sockets are in a private directory
    assert checks["tcp"] and all(ln.split()[3] == f"127.0.0.1:{port}" for ln in checks["tcp"]), checks["tcp"]
    assert checks["udp"] == [], checks["udp"]
    assert len(checks["unix_modes"]) == 2, checks["unix"]
    for path, (mode, dmode, uid) in checks["unix_modes"].items():
        assert not mode & 0o022 and dmode == 0o700 and uid == os.getuid(), (path, oct(mode), oct(dmode))
    assert set(checks["other_user"].values()) == {"PermissionError"}, checks["other_user"]
    hub = unix_socket_path(cfg.telemetry_connect[0])
    assert hub in checks["unix_modes"] and os.path.dirname(hub) == str(intruder.credentials_dir)
    assert not intruder.credentials_dir.exists()  # the credentials are gone with the run
    assert not any(os.path.exists(os.path.dirname(p)) for p in checks["unix_modes"])  # and the relay's
    assert not {clean_cfg.bus["netns"], cfg.bus["netns"]} & namespaces()  # both runs' namespaces are gone
    print(f"\nintruder: {checks['rounds']} rounds of 10 forgeries and 2 tokens, none recorded; the reader got "
          f"{ctl.size} of {n} controller samples; logger listens on:\n  " + "\n  ".join(
              checks["tcp"] + checks["unix"]))

"""Drive descriptions and the units chain (issue 13): hil.drives, the master's boot check, one bus
per axis, and the invariance of a run under the drive's own units."""
from __future__ import annotations

import json
import signal
import uuid

import can
import numpy as np
import pytest

from hil.can.split import SplitBus, node_of
from hil.cli import main
from hil.config import BusConfig, RunConfig
from hil.drives import PRESETS, AxisDrive, DriveDescription, drive_to_fmu_volts, load_description
from hil.errors import ConfigError
from hil.experiments import run as hilrun
from hil.experiments.reference import run_reference
from hil.indexes import compute_indexes

# -- the chain -------------------------------------------------------------------------------

def test_the_worked_number_of_the_docstring():
    d = PRESETS["drive-1ms"].x
    assert d.volts_to_code(1.234) == 494  # 1.234 V -> 123.4 N -> 493.6 ‰
    assert d.code_to_force(494) == pytest.approx(123.5)
    assert d.code_to_volts(494) == pytest.approx(1.235)
    assert drive_to_fmu_volts(d)(494) == pytest.approx(1.235)  # the drive applies what the master meant


def test_the_bench_preset_is_the_old_scale_and_clamps_are_the_drives():
    b = PRESETS["bench"].x
    assert b.code_per_volt == pytest.approx(32767 / 10, rel=1e-15) and b.max_code == 32767
    assert b.volts_to_code(10.0) == 32767 and b.volts_to_code(-25.0) == -32767
    d = PRESETS["drive-1ms"].x  # 10 V would be 4000 ‰, but the drive's 0x6072 is 3000 ‰
    assert d.volts_to_code(10.0) == 3000 and d.volts_to_code(-10.0) == -3000
    with pytest.raises(ValueError, match="NaN"):
        d.volts_to_code(float("nan"))
    off = AxisDrive(rated_force_N=250.0, torque_offset_permille=4)
    assert off.code_to_force(0) == pytest.approx(1.0)  # 0x60B2 is added by the drive


# (file, what its one-line error says after the file's name)
BAD_DESCRIPTIONS = [
    ('version = 2', "version: 2: should be 1"),
    ('preset = "bench"', "version: missing"),
    ('version = 1\npreset = "akd"', "preset: 'akd': should be one of bench, drive-1ms"),
    ('version = 1\n[x]\nrated_force = 3.0', "[x].rated_force: unknown field (did you mean 'rated_force_N'?)"),
    ('version = 1\n[x]\nrated_force_N = -3', "[x].rated_force_N: -3: Input should be greater than 0"),
    ('version = 1\n[x]\nposition_unit_m = nan', "[x].position_unit_m: nan: Input should be a finite"),
    ('version = 1\n[y]\nmax_torque_permille = 40000', "[y].max_torque_permille: 40000: Input should be less than"),
    ('version = 1\n[y]\nmax_torque_permille = 3000.0', "[y].max_torque_permille: 3000.0: Input should be a valid int"),
    ('version = 1\n[y]\nabort_option = true', "[y].abort_option: True: Input should be a valid int"),
    ('version = 1\n[y]\nabort_option = 7', "[y].abort_option: 7: Input should be less than or equal to 3"),
    ('version = 1\n[y]\nsync_counter_echo = 4096', "[y].sync_counter_echo: 0x1000: should be 0"),
    ('version = 1\nchannels = ["can0"]', "channels: ['can0']: Tuple should have at least 2 items"),
    ('version = 1\nnodes = [1, 128]', "nodes[1]: 128: Input should be less than or equal to 127"),
    ('version = 1\n[x.factor_group]\nfeed = 0', "[x].factor_group.feed: 0: Input should be greater than 0"),
    ('version = 1\n[x.factor_group]\nfed = 1', "[x].factor_group.fed: unknown field (did you mean 'feed'?)"),
    ('version = 1\n[envelope]\nspeed_mps = -2.0', "[envelope].speed_mps: -2.0: Input should be greater than 0"),
    ('version = 1\npresett = "bench"', "presett: unknown field (did you mean 'preset'?)"),
    ('version = 1\nspeed = 3', "speed: unknown field (known: version, preset, name"),
    ("version = [", "cannot read"),
]


def test_a_description_file_and_its_errors(tmp_path):
    path = tmp_path / "gantry.toml"
    path.write_text('version = 1\npreset = "drive-1ms"\nnodes = [3, 4]\n[x]\nrated_force_N = 300.0\n'
                    '[y.factor_group]\nencoder_increments = 5000\nfeed = 5\n[envelope]\nfollowing_error_m = 0.004\n')
    d = load_description(path)
    assert d.x.rated_force_N == 300.0 and d.y.rated_force_N == 250.0 and d.nodes == (3, 4)
    assert d.y.factor_group.encoder_increments == 5000 and d.envelope == {"following_error_m": 0.004}
    assert DriveDescription.from_dict(d.to_dict()) == d
    for text, names in BAD_DESCRIPTIONS:
        path.write_text(text)
        with pytest.raises(ConfigError, match=None) as exc:
            load_description(path)
        assert str(exc.value).startswith(f"{path}: ") and names in str(exc.value), str(exc.value)
        assert "\n" not in str(exc.value), str(exc.value)
    x = load_description({"version": 1, "x": {"rated_force_N": 2, "min_cycle_s": 0}}).x
    assert x == AxisDrive(rated_force_N=2.0, min_cycle_s=0.0)
    assert type(x.rated_force_N) is type(x.min_cycle_s) is float  # a TOML integer is a float where the field is one
    with pytest.raises(ConfigError, match="neither a preset"):
        load_description("no-such-drive")


def test_a_bad_description_on_the_command_line_is_one_line(tmp_path, capsys):
    assert main(["reference", "--drives", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "neither a preset" in err and "Traceback" not in err
    bad = tmp_path / "bad.toml"
    bad.write_text('version = 1\n[x]\nrated_force_N = -3.0\n')
    assert main(["reference", "--drives", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.endswith(f"{bad}: [x].rated_force_N: -3.0: Input should be greater than 0"), err


# -- one bus per axis -------------------------------------------------------------------------

def test_a_split_bus_routes_by_node_and_broadcasts_the_rest():
    chans = [f"split-{uuid.uuid4().hex[:6]}-{a}" for a in "xy"]
    master = SplitBus([can.Bus(interface="virtual", channel=c) for c in chans], [1, 2])
    taps = [can.Bus(interface="virtual", channel=c) for c in chans]
    try:
        for cob in (0x080, 0x201, 0x202, 0x601, 0x77F, 0x000):
            master.send(can.Message(arbitration_id=cob, data=b"\x01", is_extended_id=False))
        seen = [[m.arbitration_id for m in iter(lambda t=t: t.recv(0.05), None)] for t in taps]
        assert seen[0] == [0x080, 0x201, 0x601, 0x77F, 0x000]
        assert seen[1] == [0x080, 0x202, 0x77F, 0x000]
        taps[1].send(can.Message(arbitration_id=0x182, data=b"\x02", is_extended_id=False))
        taps[0].send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))
        got = {master.recv(0.5).arbitration_id, master.recv(0.5).arbitration_id}
        assert got == {0x181, 0x182} and master.recv(0.0) is None
    finally:
        master.shutdown()
        for t in taps:
            t.shutdown()
    assert node_of(0x080) is None and node_of(0x000) is None and node_of(0x702) == 2


def test_one_bus_per_axis_needs_the_classical_profile(tmp_path):
    cfg = RunConfig(duration=0.2, profile="fd", telemetry_hub=None)
    with pytest.raises(ConfigError, match="one bus per axis takes two channels and the classical profile"):
        hilrun.prepare(cfg, BusConfig(), BusConfig.parse("hostbus:x,y"))


def test_half_a_millisecond_fits_on_two_buses_not_on_one():
    from hil.can.busload import budget
    assert not budget("classical", 5e-4, 1_000_000, n_axes=2).fits
    assert budget("classical", 5e-4, 1_000_000, n_axes=1).fits


# -- the envelope against a run that goes unstable ----------------------------------------------

@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_the_envelope_stops_the_paper_gains_at_1_ms(tmp_path, mode):
    """Paper gains at 1 ms on the classical profile go into a limit cycle (hil study period). With
    a 100 µm contour limit the master stops in the cycle the limit is crossed: the recorded error
    never exceeds the limit by more than one period's motion (the gantry's speed times Ts), and
    the drives end disabled."""
    limit = 100e-6
    cfg = RunConfig(controller="dcarc", period=1e-3, duration=3.0, mode=mode, profile="classical",
                    telemetry_hub=None, envelope={"contour_error_m": limit, "stale_cycles": 500})
    cfg, busload = hilrun.prepare(cfg, BusConfig(), None)
    with pytest.raises(hilrun.RunError, match="outcome envelope") as exc:
        hilrun.run(cfg, tmp_path, busload)
    idx = exc.value.indexes
    assert idx["outcome"] == "envelope" and "contour error" in idx["stop"]["reason"]
    assert idx["drives_end"] and "OPERATION_ENABLED" not in idx["drives_end"]
    from hil.record import load_record
    c = load_record(tmp_path / "controller.rec")
    speed = float(np.hypot(np.diff(c["enc_x"]), np.diff(c["enc_y"])).max()) * 0.5e-6 / cfg.period
    assert np.abs(c["eps_c"]).max() <= limit + speed * cfg.period
    assert c.size < cfg.cycles


# -- the boot check and the invariance ----------------------------------------------------------

def _scaled(tmp_path, name: str, body: str):
    path = tmp_path / f"{name}.toml"
    path.write_text('version = 1\npreset = "bench"\n[x]\n' + body + '[y]\n' + body)
    return str(path)


def _lockstep(tmp_path, name, **kw) -> dict:
    cfg = RunConfig(controller="dcarc", duration=2.0, telemetry_hub=None, **kw)
    cfg, busload = hilrun.prepare(cfg, BusConfig(), None)
    return hilrun.run(cfg, tmp_path / name, busload)


def test_the_drives_units_leave_a_lockstep_run_unchanged_within_their_quantisation(tmp_path):
    """The simulated drives in other units, the description changed to match.
    Torque: rated force 250 N instead of 30.5 N (a command step of 2.5 mV instead of 0.3 mV). The
    indexes hardly move: settled εc,rms within 0.01 µm, εcM within 0.1 µm, u rms within 1 % (the
    finer command step changes only the rounding of each command).
    Position: 0.25 µm units instead of 0.5 µm (the simulated encoder is the finer one too). εc moves
    by less than 0.05 µm rms and 1 µm peak (two coarse counts); the finer encoder differentiates into
    less velocity noise, so u rms may only fall, not rise by more than 2 %."""
    base = _lockstep(tmp_path, "bench")
    force = _lockstep(tmp_path, "force", drives=_scaled(tmp_path, "force", "rated_force_N = 250.0\n"
                                                                            "max_torque_permille = 4000\n"))
    pos_file = _scaled(tmp_path, "pos", "position_unit_m = 0.25e-6\n")
    pos = _lockstep(tmp_path, "pos", drives=pos_file)
    assert base["outcome"] == force["outcome"] == pos["outcome"] == "completed"
    b, f, p = base["settled"], force["settled"], pos["settled"]
    assert abs(f["ec_rms_um"] - b["ec_rms_um"]) <= 0.01 and abs(f["ec_max_um"] - b["ec_max_um"]) <= 0.1
    assert f["u_rms_V"] == pytest.approx(b["u_rms_V"], rel=0.01)
    assert abs(p["ec_rms_um"] - b["ec_rms_um"]) <= 0.05 and abs(p["ec_max_um"] - b["ec_max_um"]) <= 1.0
    assert all(pu <= bu * 1.02 for pu, bu in zip(p["u_rms_V"], b["u_rms_V"])), (p["u_rms_V"], b["u_rms_V"])
    # the same units over the bus and in the reference, bit for bit
    ref = compute_indexes(run_reference(RunConfig(controller="dcarc", duration=2.0, drives=pos_file)), "circle")
    assert ref["ec_rms_um"] == pytest.approx(pos["ec_rms_um"], abs=1e-12)


def test_a_description_that_does_not_match_the_drive_is_refused_at_boot(tmp_path):
    cfg = RunConfig(duration=0.5, telemetry_hub=None, drives="bench", sim_drives="drive-1ms", period=1e-3,
                    profile="classical")
    cfg, busload = hilrun.prepare(cfg, BusConfig(), None)
    with pytest.raises(hilrun.RunError) as exc:
        hilrun.run(cfg, tmp_path, busload)
    text = str(exc.value)
    assert "do not match the description 'bench'; nothing was enabled" in text
    assert "0x6076:00 is 250000 on the drive, 30519 in the description" in text
    assert "0x6072:00 is 3000 on the drive, 32767 in the description" in text
    assert not (tmp_path / "indexes.json").exists() or json.loads((tmp_path / "indexes.json").read_text())["cycles"] == 0


def test_dry_run_reports_what_it_found_and_would_set_and_enables_nothing(tmp_path, capsys):
    rc = main(["run", "--dry-run", "--drives", "drive-1ms", "--profile", "classical", "--period", "0.001",
               "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "axis x: 0x6076:00 = 250000, 0x6072:00 = 3000" in out
    # lockstep (the default) paces SYNCs by the slowest answer: the clock-bound monitors stay off
    assert "0x1007:00 =" not in out and "0x1400:05 =" not in out
    assert "note: lockstep: SYNCs are paced by the slowest answer" in out
    assert "the drives match the description" in out
    assert not (tmp_path / "controller.rec").exists()  # no cycle ran
    rc = main(["run", "--dry-run", "--mode", "realtime", "--drives", "drive-1ms", "--profile", "classical",
               "--period", "0.001", "--out", str(tmp_path / "rt")])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "0x1007:00 = 500 (synchronous window" in out and "0x1400:05 = 3 (RPDO1 event timer" in out
    rc = main(["run", "--dry-run", "--sim-drives", "drive-250us", "--out", str(tmp_path / "b")])
    out = capsys.readouterr().out
    assert rc == 1 and "0x6076:00 is 400000 on the drive, 30519 in the description" in out


def test_a_period_below_the_drives_minimum_is_refused(tmp_path):
    cfg = RunConfig(duration=0.5, telemetry_hub=None, drives="drive-1ms", profile="classical", period=5e-4,
                    allow_overload=True)
    cfg, busload = hilrun.prepare(cfg, BusConfig(), None)
    with pytest.raises(hilrun.RunError, match="below the drives' minimum cycle time 1 ms"):
        hilrun.run(cfg, tmp_path, busload)


@pytest.mark.parametrize("sim, rc", [("bench", 0), ("drive-250us", 1)])
def test_hil_controller_dry_run_exits_1_on_a_mismatch_as_hil_run_does(tmp_path, capsys, sim, rc):
    from busrig import Rig

    from controller_rt.__main__ import main as controller_main

    cfg = RunConfig(duration=0.5, telemetry_hub=None, drives="bench", sim_drives=sim)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with Rig(cfg) as rig:
            path = tmp_path / "config.json"
            path.write_text(json.dumps(rig.cfg.to_dict()))
            assert controller_main(["--config", str(path), "--dry-run"]) == rc
    finally:  # a role process installs its own signal handlers: this one is the test's process
        for s, h in handlers.items():
            signal.signal(s, h)
    err = capsys.readouterr().err
    if rc:
        assert "controller: error: the drives do not match the description 'bench'" in err, err

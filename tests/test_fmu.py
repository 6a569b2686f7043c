"""Tests of the gantry plant FMUs (plant_fmu/src, plant_fmu/build.py, plant_fmu/fmu.py)."""

from __future__ import annotations

import ctypes
import math
import random
import re
import shutil
import zipfile

import pytest

from plant_fmu import build as fmubuild
from plant_fmu.build import VARIABLES, FMUBuildError, build_fmu, ensure_fmu
from plant_fmu.fmu import REQUIRED_INPUTS, REQUIRED_OUTPUTS, FMUError, GantryFMU

DT = 2e-4
RES = 0.5e-6
VERSIONS = (2, 3)

# the documented default parameter set (set 1)
DEFAULTS = dict(
    M_x=0.115, M_y=0.5, B_x=0.26, B_y=0.4, A_x=0.1, A_y=0.15, payload_kg=0.0,
    force_constant=100.0, stribeck_x=0.03, stribeck_y=0.045, stribeck_vel_x=0.005,
    stribeck_vel_y=0.005, friction_v_eps=1e-4, cog_pitch=0.03, cog1_x=0.02, cog1_y=0.03,
    cog2_x=0.006, cog2_y=0.009, cog_phase_x=0.0, cog_phase_y=1.0, cog2_phase_x=0.0,
    cog2_phase_y=0.0, u_max=10.0, encoder_resolution=0.5e-6, max_step=1e-5, x0=0.0, y0=0.0,
)
NO_FRICTION_NO_COG = dict(A_x=0.0, A_y=0.0, stribeck_x=0.0, stribeck_y=0.0, cog1_x=0.0,
                          cog1_y=0.0, cog2_x=0.0, cog2_y=0.0)
PURE_MASS = dict(NO_FRICTION_NO_COG, B_x=0.0, B_y=0.0)


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    """Both FMUs, built once into a temporary cache directory."""
    cache = tmp_path_factory.mktemp("fmu-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HIL_CACHE_DIR", str(cache))
        paths = {v: ensure_fmu(v) for v in VERSIONS}
    for p in paths.values():
        assert p.parent == cache
    return paths


def run(fmu_path, params, inputs, n, dt=DT):
    with GantryFMU(fmu_path, parameters=params) as g:
        g.set_inputs(*inputs)
        for _ in range(n):
            g.do_step(dt)
        return g.time, g.read()


# ------------------------------------------------------------------ build / validate

@pytest.mark.parametrize("v", VERSIONS)
def test_fmu_builds_and_validates(fmus, v):
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    path = fmus[v]
    assert path.is_file()
    assert validate_fmu(str(path)) == []
    names = zipfile.ZipFile(path).namelist()
    assert "sources/gantry_model.c" in names and "sources/gantry_model.h" in names
    assert f"sources/fmi{v}_gantry.c" in names
    assert any(n.startswith("binaries/") and n.endswith(".so") for n in names)
    if v == 3:
        assert "sources/buildDescription.xml" in names
    md = read_model_description(str(path))
    assert md.fmiVersion == f"{v}.0"
    assert md.coSimulation.canHandleVariableCommunicationStepSize
    assert md.defaultExperiment.stepSize == "0.0002" or float(md.defaultExperiment.stepSize) == 2e-4
    assert md.guid == fmubuild.guid_for(v)
    by_name = {x.name: x for x in md.modelVariables}
    for n in REQUIRED_INPUTS:
        assert by_name[n].causality == "input"
    for n in (*REQUIRED_OUTPUTS, "force_x", "force_y"):
        assert by_name[n].causality == "output"
    assert by_name["enc_x"].type == ("Integer" if v == 2 else "Int32")
    for n in DEFAULTS:
        assert by_name[n].causality == "parameter" and by_name[n].variability == "tunable"


@pytest.mark.parametrize("v", VERSIONS)
def test_simulate_fmu_runs(fmus, v):
    import fmpy

    res = fmpy.simulate_fmu(str(fmus[v]), stop_time=0.1, output_interval=DT,
                            start_values={"u_x": 1.0, "u_y": -2.0})
    assert math.isclose(res["time"][-1], 0.1)
    assert res["x"][-1] > 0 > res["y"][-1]


def test_value_references_agree_with_c_header(fmus):
    from fmpy import read_model_description

    text = (fmubuild.SRC_DIR / "gantry_model.h").read_text()
    block = text.split("BEGIN VR TABLE")[1].split("END VR TABLE")[0]
    c_vrs = {m[0]: int(m[1]) for m in re.findall(r"#define\s+VR_(\w+)\s+(\d+)", block)}
    py_vrs = {v.name: v.vr for v in VARIABLES}
    assert c_vrs == py_vrs
    assert len(set(py_vrs.values())) == len(py_vrs)
    for v in VERSIONS:
        md = read_model_description(str(fmus[v]))
        assert {x.name: x.valueReference for x in md.modelVariables} == py_vrs


@pytest.mark.parametrize("v", VERSIONS)
def test_default_parameters_in_c_match_documentation_and_xml(fmus, v):
    from fmpy import read_model_description

    md = read_model_description(str(fmus[v]))
    starts = {x.name: float(x.start) for x in md.modelVariables if x.causality == "parameter"}
    with GantryFMU(fmus[v]) as g:
        for name, value in DEFAULTS.items():
            assert g.get_real(name) == value, name
            assert starts[name] == value, name


# ----------------------------------------------------------------------- physics

@pytest.mark.parametrize("v", VERSIONS)
def test_pure_mass_is_exact(fmus, v):
    t, (_ex, _ey, x, y, vx, vy, fx, fy) = run(fmus[v], PURE_MASS, (1.0, 2.0, 0.0, 0.0), 2500)
    assert math.isclose(t, 0.5, rel_tol=1e-12)
    for q, qd, u, m in ((x, vx, 1.0, 0.115), (y, vy, 2.0, 0.5)):
        assert q == pytest.approx(u * t * t / (2 * m), rel=1e-12, abs=0)
        assert qd == pytest.approx(u * t / m, rel=1e-12, abs=0)
    assert (fx, fy) == (100.0, 200.0)


@pytest.mark.parametrize("v", VERSIONS)
def test_viscous_only_matches_analytic(fmus, v):
    t, (_, _, x, y, vx, vy, _, _) = run(fmus[v], NO_FRICTION_NO_COG, (1.0, 2.0, 0.0, 0.0), 2500)
    for q, qd, u, m, b in ((x, vx, 1.0, 0.115, 0.26), (y, vy, 2.0, 0.5, 0.4)):
        tau = m / b
        assert q == pytest.approx(u / b * (t - tau * (1 - math.exp(-t / tau))), rel=1e-9, abs=0)
        assert qd == pytest.approx(u / b * (1 - math.exp(-t / tau)), rel=1e-9, abs=0)


@pytest.mark.parametrize("v", VERSIONS)
def test_disturbance_adds_to_command(fmus, v):
    a = run(fmus[v], PURE_MASS, (1.0, 2.0, 0.0, 0.0), 100)[1]
    b = run(fmus[v], PURE_MASS, (0.25, 0.5, 0.75, 1.5), 100)[1]
    assert a[2:6] == pytest.approx(b[2:6], rel=1e-13)


@pytest.mark.parametrize("v", VERSIONS)
def test_encoder_counts_round_half_up_and_are_ints(fmus, v):
    rng = random.Random(1)
    with GantryFMU(fmus[v], parameters={"x0": 0.0123, "y0": -0.0071}) as g:
        for k in range(2000):
            if k % 50 == 0:
                g.set_inputs(rng.uniform(-3, 3), rng.uniform(-3, 3), 0.0, 0.0)
            g.do_step(DT)
            ex, ey, x, y, *_ = g.read()
            assert type(ex) is int and type(ey) is int
            assert ex == math.floor(x / RES + 0.5) and ey == math.floor(y / RES + 0.5)
            assert ex == round(x / RES) and ey == round(y / RES)


@pytest.mark.parametrize("v", VERSIONS)
def test_initial_positions(fmus, v):
    with GantryFMU(fmus[v], parameters={"x0": 0.01, "y0": -0.02}) as g:
        ex, ey, x, y, vx, vy, *_ = g.read()
        assert (x, y, vx, vy) == (0.01, -0.02, 0.0, 0.0)
        assert (ex, ey) == (20000, -40000)


@pytest.mark.parametrize("v", VERSIONS)
def test_payload_adds_to_both_masses(fmus, v):
    t, r = run(fmus[v], dict(PURE_MASS, payload_kg=5.2), (1.0, 2.0, 0.0, 0.0), 2500)
    assert r[2] == pytest.approx(1.0 * t * t / (2 * (0.115 + 0.052)), rel=1e-12)
    assert r[3] == pytest.approx(2.0 * t * t / (2 * (0.5 + 0.052)), rel=1e-12)
    # force_constant scales the payload's contribution
    t, r = run(fmus[v], dict(PURE_MASS, payload_kg=5.2, force_constant=52.0), (1.0, 2.0, 0, 0), 10)
    assert r[2] == pytest.approx(1.0 * t * t / (2 * (0.115 + 0.1)), rel=1e-12)


@pytest.mark.parametrize("v", VERSIONS)
def test_saturation_at_u_max(fmus, v):
    sat = run(fmus[v], PURE_MASS, (50.0, -1e6, 0.0, 0.0), 100)[1]
    lim = run(fmus[v], PURE_MASS, (10.0, -10.0, 0.0, 0.0), 100)[1]
    assert sat == lim
    assert sat[6:] == (1000.0, -1000.0)
    low = run(fmus[v], dict(PURE_MASS, u_max=2.0), (5.0, 1.5, 0.0, 0.0), 100)[1]
    ref = run(fmus[v], PURE_MASS, (2.0, 1.5, 0.0, 0.0), 100)[1]
    assert low == ref
    # the disturbance is not saturated
    dist = run(fmus[v], PURE_MASS, (50.0, 0.0, 5.0, 0.0), 100)[1]
    free = run(fmus[v], dict(PURE_MASS, u_max=20.0), (15.0, 0.0, 0.0, 0.0), 100)[1]
    assert dist[2] == pytest.approx(free[2], rel=1e-13)


def cog(q, c1, c2, ph1, ph2, pitch=0.03):
    return c1 * math.sin(2 * math.pi * q / pitch + ph1) + c2 * math.sin(4 * math.pi * q / pitch + ph2)


@pytest.mark.parametrize("v", VERSIONS)
def test_cogging_force_at_rest(fmus, v):
    x0, y0 = 0.0071, 0.0213
    params = dict(x0=x0, y0=y0, A_x=0.0, A_y=0.0, stribeck_x=0.0, stribeck_y=0.0,
                  B_x=0.0, B_y=0.0, cog2_phase_x=0.4, cog2_phase_y=-0.7)
    ax = -cog(x0, 0.02, 0.006, 0.0, 0.4) / 0.115
    ay = -cog(y0, 0.03, 0.009, 1.0, -0.7) / 0.5
    assert abs(ax) > 0.05 and abs(ay) > 0.02
    with GantryFMU(fmus[v], parameters=params) as g:
        assert g.get_real("acc_x") == pytest.approx(ax, rel=1e-12)
        assert g.get_real("acc_y") == pytest.approx(ay, rel=1e-12)
        h = 1e-7
        g.do_step(h)
        _, _, x, _y, vx, vy, _, _ = g.read()
        assert vx / h == pytest.approx(ax, rel=1e-6)
        assert vy / h == pytest.approx(ay, rel=1e-6)
        assert x - x0 == pytest.approx(ax * h * h / 2, rel=1e-4)


@pytest.mark.parametrize("v", VERSIONS)
def test_friction_at_rest_and_breakaway(fmus, v):
    # below the Coulomb level the carriage creeps only through the tanh smoothing
    _t, r = run(fmus[v], dict(DEFAULTS, cog1_x=0.0, cog2_x=0.0), (0.05, 0.0, 0.0, 0.0), 2500)
    assert abs(r[4]) < 1e-4
    # above static friction it accelerates
    _t, r = run(fmus[v], dict(DEFAULTS, cog1_x=0.0, cog2_x=0.0), (0.5, 0.0, 0.0, 0.0), 2500)
    assert r[4] > 0.1


@pytest.mark.parametrize("v", VERSIONS)
def test_step_size_independence(fmus, v):
    """doStep(0.2 ms) equals 20 x doStep(10 us): the substep count is exact."""
    with GantryFMU(fmus[v]) as a, GantryFMU(fmus[v], instance_name="b") as b:
        for g in (a, b):
            g.set_inputs(1.0, -0.5, 0.0, 0.0)
        for _ in range(200):
            a.do_step(DT)
            for _ in range(20):
                b.do_step(DT / 20)
        ra, rb = a.read(), b.read()
        assert ra[2:6] == pytest.approx(rb[2:6], rel=1e-12)


def test_fmi2_and_fmi3_bit_identical(fmus):
    rng = random.Random(7)
    inputs = [(rng.uniform(-12, 12), rng.uniform(-12, 12), rng.uniform(-1, 1), rng.uniform(-1, 1))
              for _ in range(100)]
    params = {"payload_kg": 2.0, "x0": 0.004, "y0": -0.002}
    with GantryFMU(fmus[2], params) as g2, GantryFMU(fmus[3], params) as g3:
        assert (g2.fmi_version, g3.fmi_version) == ("2.0", "3.0")
        for k in range(3000):
            u = inputs[k % len(inputs)]
            g2.set_inputs(*u)
            g3.set_inputs(*u)
            g2.do_step(DT)
            g3.do_step(DT)
            assert g2.read() == g3.read()
        assert g2.time == g3.time


@pytest.mark.parametrize("v", VERSIONS)
def test_tunable_parameter_in_step_mode(fmus, v):
    with GantryFMU(fmus[v], PURE_MASS) as g:
        g.set_inputs(1.0, 1.0, 0.0, 0.0)
        g.do_step(DT)
        g.set_parameter("payload_kg", 11.5)  # doubles M_x
        assert g.get_real("acc_x") == pytest.approx(1.0 / 0.23, rel=1e-12)
        g.set_parameter("B_x", 0.5)
        with pytest.raises(FMUError, match="max_step"):
            g.set_parameter("max_step", 1e-4)  # > 20 us is rejected by the FMU
        with pytest.raises(FMUError, match="M_x"):
            g.set_parameter("M_x", -1.0)
        g.do_step(DT)  # still usable after the rejected settings
        with pytest.raises(FMUError, match="nonexistent"):
            g.set_parameter("nonexistent", 1.0)


# ------------------------------------------------------------------ error handling

def test_missing_fmu_path(tmp_path):
    p = tmp_path / "nope" / "plant.fmu"
    with pytest.raises(FMUError, match=re.escape(str(p))):
        GantryFMU(p)


def test_fmu_lacking_required_variable(fmus, tmp_path):
    src = fmus[2]
    bad = tmp_path / "stripped.fmu"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(bad, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "modelDescription.xml":
                data = data.replace(b'name="enc_y"', b'name="enc_y_renamed"')
            zout.writestr(item, data)
    with pytest.raises(FMUError) as ei:
        GantryFMU(bad)
    assert str(bad) in str(ei.value) and "enc_y" in str(ei.value)


def test_unknown_parameter_name(fmus):
    with pytest.raises(FMUError, match="no_such_param"):
        GantryFMU(fmus[2], parameters={"no_such_param": 1.0})
    with pytest.raises(FMUError, match="x"):
        GantryFMU(fmus[3], parameters={"x": 1.0})  # an output, not a parameter


@pytest.mark.parametrize("v", VERSIONS)
def test_unknown_value_reference_is_logged(fmus, v, tmp_path):
    """Through FMPy's own API (as any FMI tool would call it): reading a value reference the
    model does not have fails with status ERROR and the FMU says why in its log."""
    import fmpy
    from fmpy import read_model_description

    md = read_model_description(str(fmus[v]))
    unzipdir = fmpy.extract(str(fmus[v]), unzipdir=str(tmp_path / "fmu"))
    messages = []
    kw = dict(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=md.coSimulation.modelIdentifier,
              instanceName="probe")
    if v == 2:
        from fmpy import calloc, free
        from fmpy.fmi2 import (
            FMU2Slave,
            fmi2CallbackAllocateMemoryTYPE,
            fmi2CallbackFreeMemoryTYPE,
            fmi2CallbackFunctions,
            fmi2CallbackLoggerTYPE,
        )
        from fmpy.logging import addLoggerProxy

        fmu = FMU2Slave(**kw)
        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(lambda env, name, status, cat, msg: messages.append(msg.decode()))
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        addLoggerProxy(ctypes.byref(cb))
        fmu.instantiate(callbacks=cb)
        read = fmu.getReal
    else:
        from fmpy.fmi3 import FMU3Slave

        fmu = FMU3Slave(**kw)
        fmu.instantiate(logMessage=lambda env, status, cat, msg: messages.append(msg.decode()))
        read = fmu.getFloat64
    try:
        with pytest.raises(Exception, match=r"(GetReal|GetFloat64) failed with status 3 \(error\)"):
            read([999])
        assert any("999" in m for m in messages), messages
    finally:
        fmu.freeInstance()


@pytest.mark.parametrize("v", VERSIONS)
def test_close_is_idempotent_and_cleans_up(fmus, v):
    g = GantryFMU(fmus[v])
    unzipdir = g.unzip_dir
    assert unzipdir.is_dir()
    g.close()
    g.close()
    assert not unzipdir.exists() and g.unzip_dir is None
    with pytest.raises(FMUError):
        g.do_step(DT)
    with pytest.raises(FMUError):
        g.read()


def test_missing_cmake_raises_build_error(monkeypatch, tmp_path):
    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path))
    real_which = shutil.which
    monkeypatch.setattr(fmubuild.shutil, "which",
                        lambda name, *a, **k: None if name == "cmake" else real_which(name, *a, **k))
    with pytest.raises(FMUBuildError, match="apt-get install") as ei:
        build_fmu(2)
    assert "cmake" in str(ei.value)
    assert list(tmp_path.iterdir()) == []


def test_missing_path_entirely(monkeypatch, tmp_path):
    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    with pytest.raises(FMUBuildError, match="apt-get install cmake gcc"):
        ensure_fmu(3)


def test_compile_error_includes_compiler_output(monkeypatch, tmp_path):
    src = tmp_path / "src"
    shutil.copytree(fmubuild.SRC_DIR, src)
    with open(src / "gantry_model.c", "a") as f:
        f.write("\nthis is not C;\n")
    monkeypatch.setattr(fmubuild, "SRC_DIR", src)
    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path / "cache"))
    with pytest.raises(FMUBuildError) as ei:
        ensure_fmu(2)
    msg = str(ei.value)
    assert "gantry_model.c" in msg and "error" in msg
    # nothing half-built is left in the cache
    assert not any(p.suffix == ".fmu" for p in (tmp_path / "cache").iterdir())
    assert not any(p.name.startswith(".build-") for p in (tmp_path / "cache").iterdir())


def test_cache_reuse_and_invalidation(fmus, monkeypatch, tmp_path):
    monkeypatch.setenv("HIL_CACHE_DIR", str(fmus[2].parent))
    assert fmubuild.cache_path(2) == fmus[2]
    assert ensure_fmu(2) == fmus[2]  # cached: same path, not rebuilt
    mtime = fmus[2].stat().st_mtime_ns
    assert ensure_fmu(2).stat().st_mtime_ns == mtime
    # a source change gives a new cache key
    src = tmp_path / "src"
    shutil.copytree(fmubuild.SRC_DIR, src)
    with open(src / "gantry_model.c", "a") as f:
        f.write("\n/* changed */\n")
    monkeypatch.setattr(fmubuild, "SRC_DIR", src)
    assert fmubuild.source_hash() not in fmus[2].name
    assert fmubuild.cache_path(2) != fmus[2]


def test_cli_build(tmp_path, capsys):
    assert fmubuild.main(["--fmi", "3", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out == [str(tmp_path.resolve() / "gantry_plant_fmi3.fmu")]
    with GantryFMU(out[0]) as g:
        assert g.fmi_version == "3.0"


@pytest.mark.parametrize("v", VERSIONS)
def test_instances_made_in_threads_leave_the_working_directory_alone(fmus, v, tmp_path, monkeypatch):
    """fmpy's constructor changes the working directory around dlopen: made by four threads at
    once (as `hil faults matrix`'s workers do), with a thread switch at nearly every bytecode, and
    closed (which deletes each instance's folder), they leave the process where it was. Without
    GantryFMU's lock around that constructor this ends in another instance's deleted folder."""
    import os
    import sys
    import threading

    monkeypatch.chdir(tmp_path)
    errors: list[str] = []

    def make_and_close():
        for _ in range(10):
            try:
                GantryFMU(fmus[v]).close()
            except Exception as exc:  # the test reports them all
                errors.append(repr(exc))

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        threads = [threading.Thread(target=make_and_close) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
    finally:
        sys.setswitchinterval(interval)
    assert errors == []
    assert os.getcwd() == str(tmp_path)

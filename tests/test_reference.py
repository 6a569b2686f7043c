"""`hil reference`: the in-process closed loop that every bus path is checked against."""
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hil.can.schedule import torque_to_volts
from hil.cli import main
from hil.config import RunConfig
from hil.drives import PRESETS
from hil.experiments.reference import FMUPool, Interrupted, run_reference, stream_reference
from hil.record import CYCLE_DTYPE, RecordWriter, load_cycles

ROOT = Path(__file__).resolve().parents[1]
CONTRACT = ["ec_rms_um", "ec_max_um", "u_rms_V", "true_ec_rms_um", "true_ec_max_um",
            "first_period", "settled", "cycles", "config"]


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    rc = main(["reference", "--controller", "dcarc", "--contour", "ellipse", "--set", "3",
               "--duration", "0.6", "--out", str(out)])
    assert rc == 0
    return out


def test_indexes_contract(short_run):
    idx = json.loads((short_run / "indexes.json").read_text())
    for key in CONTRACT:
        assert key in idx, key
    for window in ("first_period", "settled"):
        for key in ("ec_rms_um", "ec_max_um", "true_ec_rms_um", "true_ec_max_um", "u_rms_V"):
            assert key in idx[window], (window, key)
    assert idx["cycles"] == 3000
    assert idx["config"]["controller"] == "dcarc" and idx["config"]["set"] == 3
    assert len(idx["u_rms_V"]) == 2
    assert 0 < idx["settled"]["ec_rms_um"] < idx["ec_rms_um"]  # the start transient is excluded


def test_one_period_delay_and_quantisation(short_run):
    c = load_cycles(short_run / "cycles.rec")
    # commands are 16-bit codes of 10/32767 V (the bench's drive description), to the last bit
    np.testing.assert_allclose(c["u_x"], [torque_to_volts(int(v)) for v in c["cmd_x"]], rtol=1e-15, atol=0)
    np.testing.assert_array_equal(c["u_x"], [PRESETS["bench"].x.code_to_volts(int(v)) for v in c["cmd_x"]])
    assert 10.0 / 32767 <= 0.31e-3
    # the command computed in cycle k acts over [t_{k+1}, t_{k+2}]: the force sampled at t_{k+2}
    fc = 100.0  # force_constant [N/V]
    np.testing.assert_allclose(c["force_x"][2:], fc * c["u_x"][:-2], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(c["force_y"][2:], fc * c["u_y"][:-2], rtol=1e-12, atol=1e-12)
    assert np.all(c["force_x"][:2] == 0.0)
    # encoder counts at 0.5 um
    np.testing.assert_array_equal(c["enc_x"], np.floor(c["x"] / 0.5e-6 + 0.5).astype(int))


def test_bad_input_is_a_clear_error(tmp_path, capsys):
    assert main(["reference", "--duration", "0.01", "--param", "no_such_param=1", "--out", str(tmp_path)]) == 2
    assert "no_such_param" in capsys.readouterr().err
    assert main(["reference", "--duration", "0.01", "--fmu", str(tmp_path / "missing.fmu"),
                 "--out", str(tmp_path)]) == 2
    assert "missing.fmu" in capsys.readouterr().err
    assert main(["reference", "--duration", "0.01", "--param", "cog1_x", "--out", str(tmp_path)]) == 2
    assert "NAME=NUMBER" in capsys.readouterr().err
    assert main(["reference", "--duration", "-1", "--out", str(tmp_path)]) == 2
    assert "duration" in capsys.readouterr().err


def test_ctrl_c_keeps_the_completed_cycles(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "reference", "--duration", "600",
                             "--out", str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        time.sleep(6.0)  # FMU build (cached) and a few seconds of cycles
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err.decode()
    idx = json.loads((out / "indexes.json").read_text())
    assert 0 < idx["cycles"] < 3_000_000
    assert load_cycles(out / "cycles.rec").size == idx["cycles"]


def test_pipelined_reference_has_two_periods_of_delay(tmp_path):
    from hil.config import RunConfig
    from hil.experiments.reference import run_reference

    c = run_reference(RunConfig(duration=0.05, pipeline=True))
    np.testing.assert_allclose(c["force_x"][3:], 100.0 * c["u_x"][:-3], rtol=1e-12, atol=1e-12)
    assert np.all(c["force_x"][:3] == 0.0)


def test_rows_are_built_by_name_in_the_dtype_order():
    """The row helpers take their field order from the dtypes: keywords in any order land in the
    right column, and a missing or unknown field is an error, never a shifted row."""
    from hil.record import (
        CONTROLLER_DTYPE,
        CYCLE_DTYPE,
        PLANT_DTYPE,
        ControllerRow,
        CycleRow,
        PlantRow,
    )

    for helper, dtype in ((CycleRow, CYCLE_DTYPE), (ControllerRow, CONTROLLER_DTYPE), (PlantRow, PLANT_DTYPE)):
        values = {name: (float(i + 1),) * 8 if dtype.fields[name][0].shape else i + 1
                  for i, name in enumerate(dtype.names)}
        assert tuple(helper(**values)) == tuple(values[name] for name in dtype.names)  # the dtype's order
        rows = np.zeros(2, dtype)
        rows[0] = helper(**values)
        rows[1] = helper(**dict(reversed(list(values.items()))))
        for i, name in enumerate(dtype.names):
            assert np.all(rows[name] == i + 1), name
        with pytest.raises(TypeError):
            helper(**{k: v for k, v in values.items() if k != "k"})
        with pytest.raises(TypeError):
            helper(**values, no_such_field=0)


def test_a_ctrl_c_just_after_a_chunk_is_written_keeps_the_record_and_the_indexes_equal(tmp_path, monkeypatch):
    """Ctrl-C right after the third chunk of cycles reached cycles.rec, before it was counted for
    the indexes (the record would be a chunk, 500 rows, longer than indexes.json): the interrupt
    waits until the chunk is counted too. With another thread alive, as in a process that has
    loaded zenoh or dask: a SIGINT the main thread blocks goes to that thread, whose C handler
    trips the main thread's Python one at once, so only waiting for the count keeps them equal."""
    real = RecordWriter.extend
    written = []

    def extend(self, rows):
        real(self, rows)
        written.append(rows.size)
        if len(written) == 3:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)  # time for the other thread to take it: the race is decided, not left to chance

    monkeypatch.setattr(RecordWriter, "extend", extend)
    done = threading.Event()
    other = threading.Thread(target=done.wait, daemon=True)
    other.start()
    try:
        with pytest.raises(Interrupted) as info:
            stream_reference(tmp_path, RunConfig(duration=10.0).validate())
    finally:
        done.set()
        other.join(5)
    indexes = json.loads((tmp_path / "indexes.json").read_text())
    assert load_cycles(tmp_path / "cycles.rec").size == info.value.cycles == indexes["cycles"] == sum(written)


@pytest.mark.parametrize("pipeline", [False, True])
def test_the_c_loop_gives_the_python_loops_rows_bit_for_bit(monkeypatch, pipeline):
    """The reference's loop runs in C (hil/experiments/reference.c) where it can be built, in
    Python where not: set 3 (its disturbance switching on at 1.86 s), DCARC, 2.2 s, both loops, every field
    of every row equal to the bit (NaN where NaN)."""
    from hil.experiments import reference_native
    from hil.native import NativeBuildError

    cfg = RunConfig(controller="dcarc", contour="circle", set=3, duration=2.2, pipeline=pipeline)
    native = run_reference(cfg)

    def unavailable(core):
        raise NativeBuildError("no C loop in this test")

    monkeypatch.setattr(reference_native, "NativeReference", unavailable)
    python = run_reference(cfg)
    assert native.size == python.size == 11_000
    for name in CYCLE_DTYPE.names:
        assert np.array_equal(native[name], python[name], equal_nan=True), name


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_an_fmu_restarted_for_the_next_case_gives_a_new_instance_s_rows_bit_for_bit(fmi_version):
    """A campaign worker runs case after case on one FMU instance (FMUPool: fmi2Reset or fmi3Reset,
    then the case's parameters): each case's rows are those of a new instance, to the bit,
    whatever ran on it before, a heavier plant with other parameters included."""
    light = RunConfig(controller="dcarc", contour="circle", set=3, duration=0.5, fmi_version=fmi_version)
    heavy = RunConfig(controller="pid", contour="ellipse", set=2, duration=0.5, fmi_version=fmi_version,
                      plant_parameters={"M_x": 0.2, "B_y": 0.9, "payload_kg": 3.0})
    alone = {"light": run_reference(light), "heavy": run_reference(heavy)}
    pool = FMUPool()
    try:
        shared = [(name, run_reference(cfg, fmus=pool)) for name, cfg in
                  (("light", light), ("heavy", heavy), ("light", light))]
        assert len(pool) == 1  # one instance served all three
    finally:
        pool.close()
    for name, rows in shared:
        assert rows.size == 2500
        for field in CYCLE_DTYPE.names:
            assert np.array_equal(rows[field], alone[name][field], equal_nan=True), (name, field)


def test_the_reference_bench_and_its_benchmark_file(tmp_path):
    """`hil bench --reference --to-docs`: the reference's cycles/s beside real time, and a new dated
    file per run with the machine, the commit and the command (append-only: a second run of the
    day gets the next name)."""
    import argparse

    from hil.experiments.bench import bench_reference, format_reference, write_benchmark_doc

    r = bench_reference()
    assert r["cycles"] == 32500 and r["cycles_per_s"] == pytest.approx(r["cycles"] / r["seconds"])
    assert r["real_time_factor"] == pytest.approx(6.5 / r["seconds"])
    table = format_reference(r)
    assert f"| {r['cycles']} |" in table and table.startswith("| case | cycles | wall [s] | cycles/s |")
    args = argparse.Namespace(reference=True, lockstep=True, timing=False, fidelity=False, soak=False)
    md = ["# hil bench, today", "", "## The in-process reference", "", table]
    first, second = write_benchmark_doc(md, args, tmp_path), write_benchmark_doc(md, args, tmp_path)
    assert first.name.endswith("-reference-lockstep.md") and second.name.endswith("-reference-lockstep-2.md")
    text = first.read_text()
    assert "- machine: " in text and "- commit: " in text and "- command: `hil bench" in text and table in text


def test_the_campaign_bench_times_the_paper_and_the_study_on_one_and_two_workers(tmp_path):
    """`hil bench --campaign`, on one plant of the robustness study: 18 paper cases, then 6 study
    cases on 1 worker and on 2, each with its own wall time, cases/s and the ratio of the two."""
    from hil.experiments.bench import bench_campaign, format_campaign

    r = bench_campaign(tmp_path, plants=1)
    assert r["paper"]["cases"] == 18 and r["paper"]["per_case_s"] == pytest.approx(r["paper"]["seconds"] / 18)
    runs = r["robustness"]
    assert sorted(runs) == [1, 2] and all(run["cases"] == 6 for run in runs.values())
    assert r["speedup_2_over_1"] == pytest.approx(runs[2]["cases_per_s"] / runs[1]["cases_per_s"])
    assert all(run["cases_per_s"] == pytest.approx(6 / run["seconds"]) for run in runs.values())
    table = format_campaign(r)
    assert table.count("| robustness study, first 1 plants | 6 |") == 2 and "2 workers ÷ 1:" in table
    assert (tmp_path / "robustness-2" / "table.csv").is_file() and (tmp_path / "paper" / "results.json").is_file()

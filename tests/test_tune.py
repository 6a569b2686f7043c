"""`hil tune` (issue 13): gains for a period from the nominal model and the loop's delay, the
gains file, and the run that uses it."""
from __future__ import annotations

import pytest

from controller_rt.laws.gains import ArcGains, DcarcGains, PidGains
from controller_rt.laws.gains_file import load_gains, write_gains
from hil.cli import main
from hil.config import RunConfig
from hil.errors import ConfigError
from hil.experiments.reference import run_reference
from hil.experiments.tune import Spec, analyse, tune
from hil.indexes import compute_indexes

PAPER = {"pid": PidGains(), "arc": ArcGains(), "dcarc": DcarcGains()}


@pytest.mark.parametrize("controller", ["pid", "arc", "dcarc"])
def test_the_analysis_sees_what_the_runs_saw_with_the_papers_gains(controller):
    """At 0.2 ms the paper's loop is stable; at 1 ms it is not (the runs: a limit cycle against
    the 10 V saturation, u rms 7 V). The analysis must say both, or it cannot be trusted to tune."""
    assert analyse(controller, PAPER[controller], 2e-4).stable
    assert not analyse(controller, PAPER[controller], 1e-3).stable


@pytest.mark.parametrize("controller", ["pid", "arc", "dcarc"])
def test_tuned_gains_meet_the_specification_at_1_ms(controller):
    spec = Spec()
    _gains, analysis, omega = tune(controller, 1e-3, "circle", spec)
    assert analysis.stable and analysis.box_radius < 1.0
    assert analysis.meets(spec)
    for m in analysis.loops:
        assert m.modulus_margin >= spec.modulus_margin - 1e-9 and m.phase_margin_deg >= spec.phase_margin_deg - 1e-9
    # the largest bandwidth: 10 % more breaks the specification
    from hil.experiments.tune import design_gains

    wider = tuple(w * 1.1 for w in omega) if isinstance(omega, tuple) else omega * 1.1
    assert not analyse(controller, design_gains(controller, wider, spec), 1e-3).meets(spec)


# (a dcarc gains file's [gains], what its one-line error says after the file's name)
BAD_GAINS = [
    ("Ks = [1.0]", "[gains].Ks[1]: [1.0]: Field required"),
    ("Ks = [1.0, 2.0, 3.0]", "[gains].Ks: [1.0, 2.0, 3.0]: Tuple should have at most 2 items"),
    ("Kz = 1", "[gains].Kz: unknown field (known: Lambda, Ks, Gamma"),
    ("K_epss = [1.0, 2.0]", "[gains].K_epss: unknown field (did you mean 'K_eps'?)"),
    ("Lambda = [-1.0, 2.0]", "[gains].Lambda[0]: -1.0: Input should be greater than 0"),
    ("Lambda = [true, 2.0]", "[gains].Lambda[0]: True: Input should be a valid number"),
    ("sf_gain = inf", "[gains].sf_gain: inf: Input should be a finite number"),
    ("Gamma = [-1, 0, 0, 0, 0, 0, 0, 0]", "[gains].Gamma[0]: -1: Input should be greater than or equal to 0"),
    ("theta_hat_0 = [0.1, 0.55, 0.2, 0.22, 0.1, 0.15, 0.0, 2.0]",
     "[gains].theta_hat_0.7: 2.0: should lie within [theta_min, theta_max] = [-1.0, 1.0] (dn_y, (12))"),
]


def test_a_gains_file_round_trips_and_its_errors_name_the_file_and_key(tmp_path):
    gains, _, _ = tune("dcarc", 1e-3)
    path = write_gains(tmp_path / "g.toml", "dcarc", 1e-3, gains)
    assert load_gains(path, "dcarc", 1e-3) == gains
    with pytest.raises(ConfigError, match=r"period_s: 0.001: the run's period is 0.0002 s \(gains are designed"):
        load_gains(path, "dcarc", 2e-4)
    with pytest.raises(ConfigError, match="controller: 'dcarc': the run's controller is 'pid'"):
        load_gains(path, "pid")
    head = 'version = 1\ncontroller = "dcarc"\n'
    for body, names in ([(f"{head}[gains]\n{gain}", names) for gain, names in BAD_GAINS] +
                        [(head, "[gains]: missing"), (head + "gains = 3", "[gains]: expected an object of fields"),
                         ('version = 2', "version: 2: this bench reads version 1"), ("[", "cannot read")]):
        path.write_text(body)
        with pytest.raises(ConfigError) as exc:
            load_gains(path, "dcarc")
        assert str(exc.value).startswith(f"{path}: ") and names in str(exc.value), str(exc.value)
        assert "\n" not in str(exc.value), str(exc.value)
    path.write_text(head + "[gains]\nLambda = [40, 12]\n")  # TOML integers: the gains are floats
    assert load_gains(path, "dcarc").Lambda == (40.0, 12.0) and type(load_gains(path, "dcarc").Lambda[0]) is float


def test_tuned_dcarc_at_1_ms_tracks_the_circle_where_the_papers_gains_limit_cycle(tmp_path, capsys):
    """The issue's target: DCARC, circle, set 1, at 1 ms, settled εc,rms <= 15 µm with u rms < 1 V.
    The paper's gains, designed for 0.2 ms, limit-cycle at 1 ms: more than three times the tuned
    error. The reference is the lockstep run's in-process twin (bit for bit)."""
    path = tmp_path / "dcarc-1ms.toml"
    assert main(["tune", "--controller", "dcarc", "--period", "0.001", "--out", str(path)]) == 0
    out = capsys.readouterr().out
    assert "stable" in out and "UNSTABLE" not in out and str(path) in out
    run = lambda **kw: compute_indexes(run_reference(RunConfig(controller="dcarc", period=1e-3, duration=3.0, **kw)),
                                       "circle")["settled"]
    tuned, paper = run(gains=str(path)), run()
    assert tuned["ec_rms_um"] <= 15.0 and max(tuned["u_rms_V"]) < 1.0, tuned
    assert paper["ec_rms_um"] > 3 * tuned["ec_rms_um"], (paper, tuned)


def test_gains_and_rescale_gains_together_is_one_clear_error(tmp_path, capsys):
    path = write_gains(tmp_path / "g.toml", "dcarc", 1e-3, DcarcGains())
    assert main(["reference", "--period", "0.001", "--gains", str(path), "--rescale-gains",
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "choose one" in err and "Traceback" not in err


def test_a_bad_gains_file_on_the_command_line_is_one_line(tmp_path, capsys):
    path = tmp_path / "g.toml"
    path.write_text('version = 1\ncontroller = "dcarc"\n[gains]\nKs = [60.0, -36.0]\n')
    assert main(["reference", "--gains", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert err.endswith(f"{path}: [gains].Ks[1]: -36.0: Input should be greater than 0"), err

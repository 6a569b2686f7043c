"""The paper's gains are tuned for 0.2 ms; what happens at the 1 ms a classical CANopen bus allows."""
import pytest

from controller_rt.laws.gains import ArcGains, DcarcGains, PidGains, rescaled
from hil.config import RunConfig
from hil.experiments.reference import run_reference
from hil.experiments.study import format_study
from hil.indexes import compute_indexes


def test_rescaling_scales_bandwidth():
    r = 0.2
    p = rescaled(PidGains(), r)
    assert p.Kp == pytest.approx((18000 * r * r, 15000 * r * r))
    assert p.Ki == pytest.approx((300000 * r ** 3, 140000 * r ** 3))
    assert p.Kd == pytest.approx((65 * r, 120 * r))
    d = rescaled(DcarcGains(), r)
    assert d.Lambda == pytest.approx((20.0, 6.0)) and d.Ks == pytest.approx((20.0, 12.0))
    assert d.K_eps == pytest.approx((200.0, 200.0)) and d.Ka == DcarcGains().Ka
    assert d.Gamma == DcarcGains().Gamma
    assert rescaled(ArcGains(), 1.0) == ArcGains() and rescaled(DcarcGains(), 1.0) == DcarcGains()
    a = rescaled(ArcGains(), r)
    assert a.Lambda == pytest.approx((20.0, 6.0)) and a.Ks == pytest.approx((20.0, 12.0)) and a.Gamma == ArcGains().Gamma


@pytest.mark.parametrize("controller", ["pid", "dcarc"])
def test_paper_gains_are_unstable_at_1_ms_and_rescaled_gains_are_not(controller):
    def case(scale):
        cfg = RunConfig(controller=controller, duration=2.0, period=0.001, gain_scale=scale)
        return compute_indexes(run_reference(cfg), "circle")["settled"]

    paper, scaled = case(1.0), case(0.2)
    # the nominal feedforward needs about 0.4 V rms per axis; a limit cycle against the 10 V
    # saturation shows as several volts
    assert max(paper["u_rms_V"]) > 3.0
    assert max(scaled["u_rms_V"]) < 1.5
    if controller == "dcarc":  # its model compensation keeps the error down at the lower bandwidth
        assert scaled["ec_rms_um"] < paper["ec_rms_um"]


def test_study_table_names_what_failed():
    ref = {"settled": {"ec_rms_um": 1.0, "ec_max_um": 2.0}, "u_rms_V": [0.4, 0.4]}
    rows = [{"period_ms": 1.0, "gains": "paper", "gain_scale": 1.0, "reference": ref, "realtime": None,
             "error": "plant exited with code 3"}]
    text = format_study(rows)
    assert "plant exited with code 3" in text and "| 1 ms | paper (×1) | 1.00 | 2.00 | – | – | – | plant exited with code 3 |" in text

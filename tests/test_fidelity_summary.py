"""`hil bench --fidelity`'s summary of the runs (hil.experiments.fidelity.summarise): what must
hold, and which invalid runs failed on stalls alone, from the verdict's reasons as the bench
records them (the verdict's own, and the communication-loss stop's message)."""
from controller_rt.cyclic import COMMUNICATION_LOSS
from hil.experiments.fidelity import format_fidelity, stalls_only, summarise
from hil.rt.verdict import judge

# the reasons as the verdict gives them: a 5.2 ms stall of the loop (5.8 ms without a sample), a
# loop that kept its period but whose plant stalled, overruns, a run that ended in a fault stop
_FIG = {"cycles": 15000, "period_s": 2e-4, "skipped_ticks": 0}
STALL, BLIND = judge(dict(_FIG, longest_stall_s=5.2e-3, longest_without_sample_s=5.8e-3))[1]
(BLIND_ONLY,) = judge(dict(_FIG, longest_without_sample_s=3.6e-3))[1]
(OVERRUNS,) = judge(dict(_FIG, overruns=161))[1]
(FAULT,) = judge(_FIG, outcome="fault")[1]
LOSS = (f"outcome fault at cycle 8750: {COMMUNICATION_LOSS} 26 cycles in a row (limit 25); quick stop sent to every "
        "axis (the 8722 completed cycles and indexes.json are in /tmp/fid7/fidelity/run07)")
ENVELOPE = "outcome envelope at cycle 177: safety envelope: contour error 1200.0 µm beyond the limit of 1000 µm"


def _row(run, reasons, rms=1.0, mx=1.1, overrun_fraction=0.001):
    return {"run": run, "bus": "hostbus", "settled_ec_rms_um": 0.93 * rms, "settled_ec_max_um": 2.25 * mx,
            "rms_ratio": rms, "max_ratio": mx, "overruns": int(15000 * overrun_fraction),
            "overrun_fraction": overrun_fraction, "skipped_ticks": 0, "held": 10, "late_rpdo": 0,
            "longest_stall_ms": 0.5, "wake_p99_us": 10.0, "valid": not reasons, "invalid_reasons": reasons,
            "plant_sync_to_tpdo_p50_us": 9.0, "tpdo_read_p50_us": 19.0, "sync_to_rpdo_p50_us": 20.0,
            "sync_to_rpdo_p99_us": 40.0, "cpu_share": {"controller": 0.2, "plant": 0.15},
            "stopped": FAULT in reasons}


def test_stalls_alone_are_told_from_a_run_that_did_not_keep_its_period():
    assert STALL.startswith("longest stall 5.20 ms") and BLIND.startswith("longest time without a fresh sample 5.80")
    assert stalls_only([STALL, BLIND]) and stalls_only([BLIND_ONLY]) and stalls_only([FAULT, LOSS])
    assert not stalls_only([OVERRUNS, STALL])          # it did not keep its period either
    assert not stalls_only([FAULT, ENVELOPE])          # a runaway is not a stall
    assert not stalls_only([FAULT])                    # a fault of another kind
    assert not stalls_only([])                         # a valid run


def test_the_summary_counts_and_says_it():
    rows = [_row(1, []), _row(2, [STALL, BLIND]), _row(3, [FAULT, LOSS]), _row(4, [OVERRUNS], overrun_fraction=0.0107),
            _row(5, [], mx=3.5)]
    r = summarise({"date": "2026-12-19 19:52", "case": {"duration": 3.0}, "period_s": 2e-4, "pipeline": False,
                   "reference": {"settled_ec_rms_um": 0.93, "settled_ec_max_um": 2.25}, "runs": rows,
                   "cyclictest": {"p99_us": 24.0}, "wake": {"p99_us": 13.0}})
    s = r["summary"]
    assert (s["invalid_runs"], s["invalid_by_stalls_only"], s["runs_stopped"]) == (3, 2, 1)
    assert s["holds"] == {"rms": True, "max": False, "no_stop": False, "valid": False, "sync_to_rpdo": True,
                          "plant_tpdo": True, "cpu": True, "overruns": True, "wake_p99": True}
    text = format_fidelity(r)
    assert ("| ≥ 90% of runs valid, or invalid by stalls alone | 4 of 5 (3 invalid, 2 by stalls of 2 ms or more "
            "alone) | NOT met |") in text
    assert "| the valid runs' settled εcM ≤ 2.0× lockstep | 1 of 2 | NOT met |" in text
    assert "| no run ends in a stop | 1 stopped | NOT met |" in text
    assert "| each loop ≤ 25% of its core | the most: 20.0 % | holds |" in text
    slow = [dict(_row(1, []), sync_to_rpdo_p99_us=75.0, cpu_share={"controller": 0.3, "plant": 0.1})]
    s = summarise({**r, "runs": slow})["summary"]
    assert not s["holds"]["sync_to_rpdo"] and not s["holds"]["cpu"] and s["holds"]["plant_tpdo"]


def _machine(stalls, max_us):
    return {"seconds": 3.0, "cpus": [1, 0], "stall_ms": 2.0, "late_us_at_least": 1800, "stalls": stalls,
            "max_us": max_us, "thread_max_us": [max_us, 100.0]}


def test_the_machine_alone_is_measured_beside_the_runs():
    # cyclictest alone after each run: a 4.7 ms stall after run 2, none after 1, cyclictest failed after 3
    rows = [dict(_row(1, []), machine=_machine(0, 420.0)), dict(_row(2, [STALL, BLIND]), machine=_machine(2, 4747.0)),
            dict(_row(3, []), machine={"error": "cyclictest failed (exit 1)", "seconds": 3.0})]
    r = summarise({"date": "2026-12-19 21:40", "case": {"duration": 3.0}, "period_s": 2e-4, "pipeline": False,
                   "reference": {"settled_ec_rms_um": 0.93, "settled_ec_max_um": 2.25}, "runs": rows,
                   "cyclictest": {"p99_us": 24.0}, "wake": {"p99_us": 13.0}})
    s = r["summary"]
    assert (s["machine_windows"], s["machine_windows_with_stall"]) == (2, 1)
    text = format_fidelity(r)
    assert ("| ≥ 90% of runs valid, or invalid by stalls alone | 3 of 3 (1 invalid, 1 by stalls of 2 ms or more "
            "alone); cyclictest alone on CPUs 1 and 0, 3 s after each run, had a gap of 2 ms or more in 1 of 2 "
            "windows | holds |") in text
    assert "| 2, 4.75 |" in text and "| 0, 0.42 |" in text and "| cyclictest failed (exit 1) |" in text

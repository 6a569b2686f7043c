"""40 s of realtime at 0.5 ms (80,000 cycles), to show memory stays flat (hil bench --soak is the
30-minute version): every role's resident memory, sampled every 2 s, grows by at most 5 MB a minute
after the first 15 s. The 30-minute budget is 1.7 MB a minute (50 MB); over 25 s the estimate of
the slope is noisier, so the test allows 5, a tenth of the leak below. The slope is that of the
RSS floor (the least of each 10 s); for the logger the test takes its own RSS samples at moments
when nothing was queued (logger_memory). Preallocating the whole run's records, as the roles did before, grows the
controller alone by 53 MB a minute (177 bytes a cycle).

Why 0.5 ms and not 0.2: this test is about memory, and on a 2-core machine at 0.2 ms the two
realtime roles leave the logger little CPU: its queue can hold hundreds of batches for the whole
run, a slope of backlog, not of leak. At 0.5 ms the logger keeps up (0-1 batches queued) and the
slope is that of what every role keeps."""
import os
from pathlib import Path

import pytest

from hil.experiments.soak import growth_mb_per_min, soak

BOUND_MB_PER_MIN = 5.0


SECONDS, AFTER_S, PERIOD = 40.0, 15.0, 5e-4


def _stopped_early(r: dict) -> bool:
    """A run the envelope ended before 30 s (fewer than 15 s of slope)."""
    err = r["error"]
    return err is not None and err.startswith("outcome envelope") and (r["cycles"] or 0) < 30.0 / PERIOD


@pytest.mark.realtime
@pytest.mark.skipif(os.geteuid() != 0, reason="a realtime run holds its period beside other work only under "
                                                "SCHED_FIFO, which needs root (make test runs as root in CI)")
def test_forty_seconds_of_realtime_keep_every_role_s_memory_flat(tmp_path):
    # The soak's envelope leaves the contour and following errors out of reach: a stall of the
    # shared host, integrated with the torque in force as on a machine, is the verdict's to name.
    # Its travel and speed limits stay, so a run that goes away still ends; the slopes are those of
    # the samples before such a stop, and a stop before 30 of the 40 s (15 s of slope) is run once
    # more.
    def forty_seconds(out):
        return soak(out, minutes=SECONDS / 60.0, every_s=2.0, after_s=AFTER_S, period=PERIOD)

    r = forty_seconds(tmp_path / "soak")
    if _stopped_early(r):
        print(f"the envelope stopped the run early ({r['error']}; longest stall "
              f"{(r['timing'] or {}).get('longest_stall_s')} s): once more")
        r = forty_seconds(tmp_path / "soak-again")
    err = r["error"]
    assert err is None or (err.startswith("outcome envelope") and not _stopped_early(r)), err
    assert set(r["growth_mb_per_min"]) >= {"controller", "plant", "logger"}
    for role in ("controller", "plant", "logger"):
        slope = r["growth_mb_per_min"][role]
        print(f"{role}: RSS {slope:+.3f} MB/min after {AFTER_S:g} s")
        assert slope is not None and slope <= BOUND_MB_PER_MIN, (role, slope)
    assert r["lost_samples"]["total"] == 0
    assert r["indexes_match_report"] is True
    assert (Path(r["out"]) / "soak_rss.png").stat().st_size > 0


def test_the_growth_estimate_sees_a_leak():
    """The slope estimate itself, on a process that leaks 53 MB a minute and one that does not."""
    leak = [{"t_s": t, "controller": {"rss_mb": 100 + 53 * t / 60}} for t in range(0, 120, 2)]
    flat = [{"t_s": t, "controller": {"rss_mb": 100 + (t % 7) * 0.1}} for t in range(0, 120, 2)]
    # the logger's backlog: +8 MB for 4 s late in the run, written and freed again
    burst = [{"t_s": t, "logger": {"rss_mb": 100 + (8 if 44 <= t < 48 else 0)}} for t in range(0, 62, 2)]
    leak_burst = [{"t_s": t, "logger": {"rss_mb": 100 + 53 * t / 60 + (8 if 44 <= t < 48 else 0)}}
                  for t in range(0, 62, 2)]
    assert growth_mb_per_min(leak, "controller", 15) > 50
    assert abs(growth_mb_per_min(flat, "controller", 15)) < 0.5
    assert abs(growth_mb_per_min(burst, "logger", 15)) < 0.5  # a plain least-squares slope: 6 MB/min
    assert growth_mb_per_min(leak_burst, "logger", 15) > 45

"""What every test shares."""
import fcntl
import gc
import json
import os
import signal
import sys

import pytest

from hil.net import free_port

# The default telemetry hub (tcp/127.0.0.1:7447) stands for a free port of this session's
# (hil.telemetry.session.standing_for), in this process and the ones it starts: two suites side by
# side, or a suite beside a user's run, never share a hub.
os.environ.setdefault("HIL_TELEMETRY_HUB", f"tcp/127.0.0.1:{free_port()}")

# A shell starts a background job with SIGINT ignored, and an ignored signal stays ignored across
# exec: the Ctrl-C tests (here and in the processes they start) would see no KeyboardInterrupt.
# Python's own handler here makes the children start with the default disposition again.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

# tests/vendor holds other projects' tests, run through the modules that adapt them (README there)
collect_ignore = ["vendor"]


@pytest.fixture(scope="session")
def paper_run(tmp_path_factory):
    """`hil paper` once a session: the paper's claims (test_paper.py) and the golden table
    (test_golden.py) read the same results.json. Returns (its directory, results)."""
    from hil.cli import main

    out = tmp_path_factory.mktemp("paper")
    assert main(["paper", "--out", str(out)]) == 0
    return out, json.loads((out / "results.json").read_text())


# Tests marked `realtime` (or `timing`) run SCHED_FIFO loops pinned to CPUs 0 and 1 and judge what
# those CPUs give them: two suites side by side take turns for them, by a lock of the machine's,
# instead of each judging a loop that the other suite's loops preempt. One lock per user: only
# root gets SCHED_FIFO, and another user's suite could not open a file root made in /tmp.
REALTIME_LOCK = os.environ.get("HIL_REALTIME_LOCK", f"/tmp/hil-bench-realtime-{os.getuid()}.lock")


@pytest.fixture(autouse=True)
def one_realtime_test_on_the_machine(request):
    if request.node.get_closest_marker("realtime") is None and request.node.get_closest_marker("timing") is None:
        yield
        return
    with open(REALTIME_LOCK, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, also on a failure
        yield



@pytest.fixture(autouse=True)
def the_process_left_as_found():
    """A test that runs a role in its own process (a ControllerRole, a Plant) leaves the process
    as it found it: the garbage collector on, the scheduler and the CPUs, the GIL's switch
    interval (hil.rt.setup.restore undoes what setup_realtime did)."""
    def state():
        return gc.isenabled(), os.sched_getscheduler(0), os.sched_getaffinity(0), sys.getswitchinterval()

    before = state()
    yield
    assert state() == before, "the test left the process changed: (gc on, scheduler, CPUs, GIL interval)"

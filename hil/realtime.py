"""Real-time set-up of the controller process and the clocks of its 0.2 ms loop.

`setup_realtime` tunes the calling thread/process (SCHED_FIFO, mlockall, CPU affinity, 1 ns timer
slack, frozen and disabled gc). Every step degrades to a warning: nothing here raises because the
host refused a privilege. `restore` undoes what `setup_realtime` changed; `realtime(...)` is the
same pair as a context manager.

`DeadlineClock` runs a loop on absolute deadlines: tick n is due at exactly ``t0 + n*period``
(integer nanoseconds on CLOCK_MONOTONIC), so wake-up errors never accumulate. It sleeps until
``spin_ns`` before the deadline and busy-spins the rest of the way (see shared/notes/environment.md,
"Timing on this VM": the default 50 µs timer slack and the wake-up latency dominate plain sleeps).

`NaiveClock` is the deliberately broken loop -- ``time.sleep(period)`` each tick -- whose lateness,
measured against the same grid, grows without bound. The timing tests use it to show that they
can fail.

Both clocks take injectable ``clock_ns`` and ``sleep`` functions so that unit tests can drive them
with a fake clock.
"""
from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno as _errno
import gc
import logging
import os
import time
from dataclasses import dataclass
from typing import Callable, Iterator

log = logging.getLogger("hil.realtime")

# Linux constants (x86-64 / generic ABI)
MCL_CURRENT = 1
MCL_FUTURE = 2
PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30


# A role's other Python threads (telemetry's sender) hand the GIL back after this long, not 5 ms.
GIL_SWITCH_S = 50e-6


@dataclass
class SetupStep:
    """Outcome of one real-time set-up step. ``ok`` is False when the host refused it."""
    name: str
    ok: bool
    detail: str


# What setup_realtime changed, so that restore() can undo it (None = left untouched).
_saved: dict = {}


def _libc():
    """The C library, loaded with use_errno=True (tests monkeypatch this)."""
    name = ctypes.util.find_library("c") or "libc.so.6"
    return ctypes.CDLL(name, use_errno=True)


def _errno_text(e: int) -> str:
    return f"errno {e} ({_errno.errorcode.get(e, '?')}: {os.strerror(e)})"


def _step(steps: list[SetupStep], name: str, ok: bool, detail: str) -> None:
    steps.append(SetupStep(name, ok, detail))
    if not ok:
        log.warning("real-time set-up: %s refused: %s", name, detail)


def setup_realtime(priority: int | None = 80, cpu: int | None = None, lock_memory: bool = True,
                   freeze_gc: bool = True) -> list[SetupStep]:
    """Make the calling thread as real-time as the host allows. Never raises.

    Returns exactly five steps, in this order, one per feature:
    ``sched_fifo``, ``mlockall``, ``affinity``, ``timer_slack``, ``gc``. A feature not requested
    (``priority=None``, ``lock_memory=False``, ``cpu=None``, ``freeze_gc=False``) gives a step with
    ``ok=True`` and a detail starting with "not requested". A refused step has ``ok=False``, its
    reason in ``detail``, and is also logged as a warning on the ``hil.realtime`` logger.

    Scheduler, affinity and timer slack apply to the calling *thread* (pid 0): call this from the
    thread that runs the loop. mlockall and gc are process-wide.
    """
    steps: list[SetupStep] = []
    _saved.clear()
    libc = None
    libc_error = ""
    prev_slack = -1
    try:
        libc = _libc()
        # read before SCHED_FIFO: the kernel reports (and keeps) 0 slack for RT tasks
        prev_slack = libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    except Exception as exc:
        libc_error = f"libc not loadable ({type(exc).__name__}: {exc})"

    # 1. SCHED_FIFO
    if priority is None:
        _step(steps, "sched_fifo", True, "not requested (SCHED_OTHER kept)")
    else:
        try:
            prev = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            _saved["sched"] = prev
            _step(steps, "sched_fifo", True, f"SCHED_FIFO priority {priority}")
        except Exception as exc:  # PermissionError, OSError (EINVAL), AttributeError off Linux
            _step(steps, "sched_fifo", False,
                  f"SCHED_FIFO priority {priority} refused ({type(exc).__name__}: {exc}); "
                  "running SCHED_OTHER: expect far larger wake-up latency")

    # 2. mlockall
    if not lock_memory:
        _step(steps, "mlockall", True, "not requested (memory may be paged)")
    elif libc is None:
        _step(steps, "mlockall", False, libc_error)
    else:
        try:
            ctypes.set_errno(0)
            rc = libc.mlockall(MCL_CURRENT | MCL_FUTURE)
            if rc == 0:
                _saved["mlock"] = True
                _step(steps, "mlockall", True, "MCL_CURRENT|MCL_FUTURE")
            else:
                e = ctypes.get_errno()
                hint = " (RLIMIT_MEMLOCK too low or no CAP_IPC_LOCK)" if e in (
                    _errno.EPERM, _errno.ENOMEM) else ""
                _step(steps, "mlockall", False, f"mlockall failed: {_errno_text(e)}{hint}; "
                      "page faults may stall the loop")
        except Exception as exc:
            _step(steps, "mlockall", False, f"mlockall unavailable ({type(exc).__name__}: {exc})")

    # 3. CPU affinity
    if cpu is None:
        _step(steps, "affinity", True, "not requested (any CPU)")
    else:
        try:
            prev_aff = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {cpu})
            _saved["affinity"] = prev_aff
            _step(steps, "affinity", True, f"pinned to CPU {cpu}")
        except Exception as exc:
            _step(steps, "affinity", False,
                  f"pinning to CPU {cpu} refused ({type(exc).__name__}: {exc})")

    # 4. timer slack 1 ns
    if libc is None:
        _step(steps, "timer_slack", False, libc_error)
    else:
        try:
            ctypes.set_errno(0)
            rc = libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0)
            if rc == 0:
                if prev_slack >= 0:
                    _saved["slack"] = prev_slack
                _step(steps, "timer_slack", True, f"1 ns (was {prev_slack} ns)"
                      + (" (the kernel gives SCHED_FIFO tasks 0 slack anyway)"
                         if "sched" in _saved else ""))
            else:
                _step(steps, "timer_slack", False,
                      f"prctl(PR_SET_TIMERSLACK) failed: {_errno_text(ctypes.get_errno())}; "
                      "sleeps may overshoot by the default 50 µs slack")
        except Exception as exc:
            _step(steps, "timer_slack", False, f"prctl unavailable ({type(exc).__name__}: {exc})")

    # 5. gc
    if not freeze_gc:
        _step(steps, "gc", True, "not requested (gc stays enabled)")
    else:
        try:
            was_enabled = gc.isenabled()
            gc.collect()
            gc.freeze()
            gc.disable()
            _saved["gc"] = was_enabled
            _step(steps, "gc", True,
                  f"frozen ({gc.get_freeze_count()} objects) and disabled; call restore() at the end")
        except Exception as exc:
            _step(steps, "gc", False, f"gc freeze/disable failed ({type(exc).__name__}: {exc})")

    return steps


def restore() -> list[SetupStep]:
    """Undo what the last `setup_realtime` changed (gc, scheduler, memory lock, affinity, slack).

    Never raises; returns one step per thing it put back.
    """
    steps: list[SetupStep] = []
    if "gc" in _saved:
        try:
            gc.unfreeze()
            if _saved["gc"]:
                gc.enable()
            _step(steps, "gc", True, "unfrozen" + (" and re-enabled" if _saved["gc"] else ""))
        except Exception as exc:
            _step(steps, "gc", False, f"{type(exc).__name__}: {exc}")
    if "sched" in _saved:
        policy, prio = _saved["sched"]
        try:
            os.sched_setscheduler(0, policy, os.sched_param(prio))
            _step(steps, "sched_fifo", True, f"policy {policy} priority {prio} restored")
        except Exception as exc:
            _step(steps, "sched_fifo", False, f"{type(exc).__name__}: {exc}")
    if "affinity" in _saved:
        try:
            os.sched_setaffinity(0, _saved["affinity"])
            _step(steps, "affinity", True, f"CPUs {sorted(_saved['affinity'])} restored")
        except Exception as exc:
            _step(steps, "affinity", False, f"{type(exc).__name__}: {exc}")
    if "mlock" in _saved or "slack" in _saved:
        try:
            libc = _libc()
            if "mlock" in _saved:
                rc = libc.munlockall()
                _step(steps, "mlockall", rc == 0,
                      "munlockall" if rc == 0 else _errno_text(ctypes.get_errno()))
            if "slack" in _saved:
                rc = libc.prctl(PR_SET_TIMERSLACK, _saved["slack"], 0, 0, 0)
                _step(steps, "timer_slack", rc == 0, f"{_saved['slack']} ns restored" if rc == 0
                      else _errno_text(ctypes.get_errno()))
        except Exception as exc:
            _step(steps, "libc", False, f"{type(exc).__name__}: {exc}")
    _saved.clear()
    return steps


@contextlib.contextmanager
def realtime(priority: int | None = 80, cpu: int | None = None, lock_memory: bool = True,
             freeze_gc: bool = True) -> Iterator[list[SetupStep]]:
    """``with realtime(...) as steps:`` = setup_realtime(...) then restore() on the way out."""
    steps = setup_realtime(priority=priority, cpu=cpu, lock_memory=lock_memory,
                           freeze_gc=freeze_gc)
    try:
        yield steps
    finally:
        restore()


def format_setup(steps: list[SetupStep]) -> str:
    """Start-up report, one line per step, e.g. ``  [ ok ] sched_fifo   SCHED_FIFO priority 80``."""
    n_bad = sum(not s.ok for s in steps)
    head = "real-time set-up: " + ("all steps applied" if n_bad == 0
                                   else f"{n_bad} of {len(steps)} steps REFUSED")
    width = max((len(s.name) for s in steps), default=0)
    lines = [head] + [f"  [{' ok ' if s.ok else 'WARN'}] {s.name:<{width}}  {s.detail}"
                      for s in steps]
    return "\n".join(lines)


class _ClockBase:
    """Shared state of the loop clocks.

    Attributes (all integers, nanoseconds on the injected clock):
      period_ns    the period, ``round(period_s * 1e9)``
      t0_ns        the deadline of tick 0
      k            index of the *pending* tick: the one the next ``wait()`` waits for
      deadline_ns  its deadline, always exactly ``t0_ns + k * period_ns``
      served_k     index of the tick the last ``wait()`` served (-1 before the first)
      last_wake_ns clock reading at the end of the last ``wait()``
      overruns     number of times wait() found its deadline passed by more than one period
      skipped      total ticks that were never served because of those overruns
    """

    def __init__(self, period_s: float, clock_ns: Callable[[], int] | None = None,
                 sleep: Callable[[float], None] | None = None):
        if period_s <= 0:
            raise ValueError("period_s must be positive")
        self.period_s = period_s
        self.period_ns = int(round(period_s * 1e9))
        self._clock = clock_ns if clock_ns is not None else time.monotonic_ns  # CLOCK_MONOTONIC
        self._sleep = sleep if sleep is not None else time.sleep
        self.t0_ns: int | None = None
        self.k = 0
        self.deadline_ns: int | None = None
        self.served_k = -1
        self.last_wake_ns: int | None = None
        self.overruns = 0
        self.skipped = 0

    def start(self, t0_ns: int | None = None) -> int:
        """Set tick 0's deadline (default: now + one period) and reset the counters."""
        if t0_ns is None:
            t0_ns = self._clock() + self.period_ns
        self.t0_ns = int(t0_ns)
        self.k = 0
        self.deadline_ns = self.t0_ns
        self.served_k = -1
        self.last_wake_ns = None
        self.overruns = 0
        self.skipped = 0
        return self.t0_ns

    def wait(self) -> int:  # pragma: no cover - overridden
        raise NotImplementedError

    def ticks(self, n: int) -> Iterator[tuple[int, int]]:
        """Yield ``(k, lateness_ns)`` for the grid ticks ``k`` in ``[k_now, k_now + n)``.

        Starts the clock first if it was not started. Ticks skipped after an overrun are not
        yielded, so fewer than ``n`` pairs come out when there were overruns (the loop still
        ends at the same grid index, i.e. after the same wall time).
        """
        if self.deadline_ns is None:
            self.start()
        end = self.k + n
        wait = self.wait
        while self.k < end:
            lateness = wait()
            if self.served_k >= end:  # an overrun skipped past the end
                return
            yield self.served_k, lateness


class DeadlineClock(_ClockBase):
    """Absolute-deadline loop clock: tick n is due at ``t0_ns + n * period_ns`` exactly.

    ``wait()`` sleeps (``time.sleep``) until ``spin_ns`` before the pending deadline, busy-spins on
    the clock until the deadline, and returns the lateness ``wake - deadline`` in ns (>= 0 with a
    monotonic clock). It then advances to the next tick.

    Late ticks: a deadline passed by at most one period is served at once (late). A deadline
    passed by *more* than one period is an overrun: ``overruns`` += 1, and instead of serving the
    missed ticks in a burst the clock jumps to tick ``m``, the smallest grid index with
    ``t0_ns + m * period_ns >= now``; ``skipped`` += ``m - k`` (the ticks k..m-1 are never served).
    E.g. the previous tick was served on time at t_j and the work then took exactly 5 periods:
    ticks j+1..j+4 are skipped (skipped = 4) and tick j+5 is served at once; had the work taken a
    hair more, tick j+5 would be skipped too (skipped = 5) and tick j+6 waited for.

    No allocation-heavy work (lists, logging) happens inside ``wait()``.
    """

    def __init__(self, period_s: float, spin_ns: int = 60_000,
                 clock_ns: Callable[[], int] | None = None,
                 sleep: Callable[[float], None] | None = None, catch_up: bool = False):
        super().__init__(period_s, clock_ns, sleep)
        self.spin_ns = int(spin_ns)
        # catch_up: after a stall, serve the missed ticks at once, one after the other, so that
        # the n-th tick served is always tick n (due at t0 + n * period): the count never drifts
        self.catch_up = bool(catch_up)

    def wait(self) -> int:
        dl = self.deadline_ns
        if dl is None:
            raise RuntimeError("DeadlineClock.wait() before start()")
        clock = self._clock
        period = self.period_ns
        now = clock()
        if now - dl > period and self.catch_up:
            self.overruns += 1
        elif now - dl > period:  # overrun: skip ahead on the grid, no catch-up burst
            t0 = self.t0_ns
            m = -((t0 - now) // period)  # ceil((now - t0) / period)
            self.overruns += 1
            self.skipped += m - self.k
            self.k = m
            dl = t0 + m * period
        rest = dl - self.spin_ns - now
        if rest > 0:
            self._sleep(rest * 1e-9)
            now = clock()
        while now < dl:
            now = clock()
        k = self.k
        self.served_k = k
        self.k = k + 1
        self.deadline_ns = self.t0_ns + (k + 1) * period
        self.last_wake_ns = now
        return now - dl


class NaiveClock(_ClockBase):
    """The deliberately broken loop: ``time.sleep(period)`` each tick, no deadline arithmetic.

    Lateness is still reported against the grid ``t0_ns + n * period_ns``, so the drift (every
    tick's sleep overshoot plus the loop's own run time) accumulates visibly. Never counts
    overruns or skipped ticks: it does not know it is late.
    """

    def wait(self) -> int:
        dl = self.deadline_ns
        if dl is None:
            raise RuntimeError("NaiveClock.wait() before start()")
        self._sleep(self.period_s)
        now = self._clock()
        k = self.k
        self.served_k = k
        self.k = k + 1
        self.deadline_ns = self.t0_ns + (k + 1) * self.period_ns
        self.last_wake_ns = now
        return now - dl

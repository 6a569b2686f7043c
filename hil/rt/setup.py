"""Real-time set-up of the controller process and the clocks of its 0.2 ms loop.

`setup_realtime` tunes the calling thread/process (SCHED_FIFO, mlockall, CPU affinity, 1 ns timer
slack, frozen and disabled gc) and holds the CPUs' PM QoS latency at 0 while the process runs.
Every step degrades to a warning: nothing here raises because the host refused a privilege.
`restore` undoes what `setup_realtime` changed; `realtime(...)` is the same pair as a context
manager.

The loop clocks are in hil.rt.clock.
"""
from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno as _errno
import gc
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass

log = logging.getLogger("hil.realtime")

# Linux constants (x86-64 / generic ABI)
MCL_CURRENT = 1
MCL_FUTURE = 2
# locked as each page is first touched (Linux 4.4): a role maps about twice what it touches (the
# libraries' whole text, numpy's buffers), and a full lock would make all of it resident; the
# cyclic loops touch theirs in their first cycles, and the rings are written through when made
# (docs/realtime.md, "Real-time set-up")
MCL_ONFAULT = 4
PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30
# PM QoS: while a process keeps this open with a value written, no CPU enters an idle state
# whose exit takes longer (cyclictest holds 0 the same way). Without it an idle vCPU halts
# (cpuidle haltpoll) and every wake-up is tens of µs later (docs/architecture.md)
CPU_DMA_LATENCY = "/dev/cpu_dma_latency"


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
                   freeze_gc: bool = True, cpu_latency_us: int | None = 0) -> list[SetupStep]:
    """Make the calling thread as real-time as the host allows. Never raises.

    Returns exactly six steps, in this order, one per feature:
    ``sched_fifo``, ``mlockall``, ``affinity``, ``timer_slack``, ``gc``, ``cpu_latency`` (the PM
    QoS CPU latency held, process-wide, until `restore`). A feature not requested
    (``priority=None``, ``lock_memory=False``, ``cpu=None``, ``freeze_gc=False``,
    ``cpu_latency_us=None``) gives a step with
    ``ok=True`` and a detail starting with "not requested". A refused step has ``ok=False``, its
    reason in ``detail``, and is also logged as a warning on the ``hil.realtime`` logger.

    Scheduler, affinity and timer slack apply to the calling *thread* (pid 0): call this from the
    thread that runs the loop. mlockall and gc are process-wide.
    """
    steps: list[SetupStep] = []
    _saved.clear()
    libc, libc_error, prev_slack = _libc_and_slack()
    _set_sched_fifo(steps, priority)
    _lock_memory(steps, lock_memory, libc, libc_error)
    _pin_to_cpu(steps, cpu)
    _set_timer_slack(steps, libc, libc_error, prev_slack)
    _freeze_gc(steps, freeze_gc)
    _hold_cpu_latency(steps, cpu_latency_us)
    return steps


def _libc_and_slack():
    """(libc or None, why it is not usable or "", the timer slack before the set-up or -1)."""
    libc = None
    libc_error = ""
    prev_slack = -1
    try:
        libc = _libc()
        # read before SCHED_FIFO: the kernel reports (and keeps) 0 slack for RT tasks
        prev_slack = libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    except Exception as exc:
        libc_error = f"libc not loadable ({type(exc).__name__}: {exc})"
    return libc, libc_error, prev_slack


def _set_sched_fifo(steps: list[SetupStep], priority: int | None) -> None:
    """Step ``sched_fifo``: the calling thread to SCHED_FIFO at `priority`."""
    if priority is None:
        _step(steps, "sched_fifo", True, "not requested (SCHED_OTHER kept)")
        return
    try:
        prev = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        _saved["sched"] = prev
        _step(steps, "sched_fifo", True, f"SCHED_FIFO priority {priority}")
    except Exception as exc:  # PermissionError, OSError (EINVAL), AttributeError off Linux
        _step(steps, "sched_fifo", False,
              f"SCHED_FIFO priority {priority} refused ({type(exc).__name__}: {exc}); "
              "running SCHED_OTHER: expect far larger wake-up latency")


def _lock_memory(steps: list[SetupStep], lock_memory: bool, libc, libc_error: str) -> None:
    """Step ``mlockall``: the process's memory, present and future, locked in RAM."""
    if not lock_memory:
        _step(steps, "mlockall", True, "not requested (memory may be paged)")
        return
    if libc is None:
        _step(steps, "mlockall", False, libc_error)
        return
    try:
        flags, named = MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT, "MCL_CURRENT|MCL_FUTURE|MCL_ONFAULT"
        ctypes.set_errno(0)
        rc = libc.mlockall(flags)
        if rc != 0 and ctypes.get_errno() == _errno.EINVAL:  # a kernel without MCL_ONFAULT
            flags, named = MCL_CURRENT | MCL_FUTURE, "MCL_CURRENT|MCL_FUTURE"
            rc = libc.mlockall(flags)
        if rc == 0:
            _saved["mlock"] = True
            _step(steps, "mlockall", True, named)
        else:
            e = ctypes.get_errno()
            hint = " (RLIMIT_MEMLOCK too low or no CAP_IPC_LOCK)" if e in (
                _errno.EPERM, _errno.ENOMEM) else ""
            _step(steps, "mlockall", False, f"mlockall failed: {_errno_text(e)}{hint}; "
                  "page faults may stall the loop")
    except Exception as exc:
        _step(steps, "mlockall", False, f"mlockall unavailable ({type(exc).__name__}: {exc})")


def _pin_to_cpu(steps: list[SetupStep], cpu: int | None) -> None:
    """Step ``affinity``: the calling thread pinned to `cpu`."""
    if cpu is None:
        _step(steps, "affinity", True, "not requested (any CPU)")
        return
    try:
        prev_aff = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {cpu})
        _saved["affinity"] = prev_aff
        _step(steps, "affinity", True, f"pinned to CPU {cpu}")
    except Exception as exc:
        _step(steps, "affinity", False,
              f"pinning to CPU {cpu} refused ({type(exc).__name__}: {exc})")


def _set_timer_slack(steps: list[SetupStep], libc, libc_error: str, prev_slack: int) -> None:
    """Step ``timer_slack``: the calling thread's timer slack to 1 ns."""
    if libc is None:
        _step(steps, "timer_slack", False, libc_error)
        return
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


def _freeze_gc(steps: list[SetupStep], freeze_gc: bool) -> None:
    """Step ``gc``: one last collection, then the survivors frozen and the collector disabled."""
    if not freeze_gc:
        _step(steps, "gc", True, "not requested (gc stays enabled)")
        return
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


def _hold_cpu_latency(steps: list[SetupStep], cpu_latency_us: int | None) -> None:
    """Step ``cpu_latency``: `cpu_latency_us` written to the PM QoS file, which stays open (and
    the latency held) until `restore`."""
    if cpu_latency_us is None:
        _step(steps, "cpu_latency", True, "not requested (idle CPUs may sleep deeply)")
        return
    try:
        fd = os.open(CPU_DMA_LATENCY, os.O_WRONLY | os.O_CLOEXEC)
        try:
            os.write(fd, int(cpu_latency_us).to_bytes(4, "little", signed=True))
        except BaseException:
            os.close(fd)
            raise
        _saved["pm_qos"] = fd
        _step(steps, "cpu_latency", True, f"{cpu_latency_us} µs held on {CPU_DMA_LATENCY} (idle CPUs poll)")
    except Exception as exc:
        _step(steps, "cpu_latency", False,
              f"{CPU_DMA_LATENCY} refused ({type(exc).__name__}: {exc}); idle CPUs may halt and each "
              "wake-up take tens of µs longer")


def restore() -> list[SetupStep]:
    """Undo what the last `setup_realtime` changed (gc, scheduler, memory lock, affinity, slack,
    the PM QoS latency).

    Never raises; returns one step per thing it put back.
    """
    steps: list[SetupStep] = []
    if "pm_qos" in _saved:
        try:
            os.close(_saved["pm_qos"])
            _step(steps, "cpu_latency", True, f"{CPU_DMA_LATENCY} released")
        except Exception as exc:
            _step(steps, "cpu_latency", False, f"{type(exc).__name__}: {exc}")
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


def helpers_off_loop_cpu(cfg, loop_cpu: int | None) -> None:
    """Realtime mode: move this process to the other CPUs before it starts helper threads (zenoh's
    runtime, telemetry's sender), which inherit the affinity; the loop's thread then pins itself
    to `loop_cpu` (setup_realtime) and has that CPU to itself."""
    if cfg.mode != "realtime" or loop_cpu is None:
        return
    others = set(os.sched_getaffinity(0)) - {loop_cpu}
    if others:
        os.sched_setaffinity(0, others)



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

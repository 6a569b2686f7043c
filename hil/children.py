"""Child processes the bench starts (roles, the logger, a VM, benchmark peers): started in a
session of their own, stopped by their process group, always reaped.

Only what this process started is ever signalled, by the PID it got from `start`.
"""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
POLL_S = 0.005


def python_env(**extra: str) -> dict:
    """The environment of a Python child: this checkout first on PYTHONPATH, unbuffered output."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", **extra)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def python_module(module: str, *args: str, prefix: Iterable[str] = ()) -> list[str]:
    """argv of `python -m module args...`, after an optional prefix (e.g. `ip netns exec NS`)."""
    return [*prefix, sys.executable, "-m", module, *args]


def start(argv: list[str], *, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=None, text: bool = True,
          env: dict | None = None, cwd: Path | None = ROOT) -> subprocess.Popen:
    """A child in a new session (so its own process group), stdin from /dev/null unless given."""
    return subprocess.Popen(list(argv), stdin=stdin, stdout=stdout, stderr=stderr, text=text,
                            env=python_env() if env is None else env, cwd=str(cwd) if cwd else None,
                            start_new_session=True)


def group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except (ProcessLookupError, PermissionError):
        return False


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, sig)


def stop(procs: Iterable[subprocess.Popen], grace: float = 0.05, reap_timeout: float = 5.0) -> None:
    """SIGTERM the process group of every live child, SIGKILL the groups still alive `grace`
    seconds later, and reap every child. A group is signalled even when its leader is gone (qemu
    may outlive vng)."""
    procs = list(procs)
    live = [p for p in procs if (p.poll() is None or group_alive(p.pid))]
    for p in live:
        _signal_group(p, signal.SIGCONT)  # a stalled child (a fault) could not act on SIGTERM
        _signal_group(p, signal.SIGTERM)
    end = time.monotonic() + grace
    while time.monotonic() < end:
        for p in live:
            p.poll()  # reap the leader, or its group stays "alive" as a zombie
        if not any(group_alive(p.pid) for p in live):
            break
        time.sleep(POLL_S)
    for p in live:
        if p.poll() is None or group_alive(p.pid):
            _signal_group(p, signal.SIGKILL)
    for p in procs:
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(timeout=reap_timeout)


def describe_exit(name: str, returncode: int) -> str:
    """"plant was killed by SIGKILL" / "plant exited with code 3"."""
    if returncode < 0:
        return f"{name} was killed by {signal.Signals(-returncode).name}"
    return f"{name} exited with code {returncode}"

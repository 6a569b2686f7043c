"""The paper's control laws, pure functions: (gains, state, q, q', reference, Ts) -> (u, state', errors).

A registry by name, so the CLI and every role pick a law with the same string.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from .arc import AdaptiveState, arc_step
from .dcarc import dcarc_step
from .gains import ArcGains, DcarcGains, PidGains, rescaled
from .pid import PidState, pid_step


@dataclass(frozen=True)
class Law:
    name: str
    step: Callable
    gains: Any
    initial_state: Callable[[Any], Any]

    def theta_hat(self, state) -> tuple:
        """The adaptive estimates of a state, or NaNs for a law without adaptation."""
        return getattr(state, "theta_hat", (float("nan"),) * 8)


LAWS = {
    "pid": Law("pid", pid_step, PidGains(), lambda g: PidState()),
    "arc": Law("arc", arc_step, ArcGains(), lambda g: AdaptiveState(tuple(g.theta_hat_0))),
    "dcarc": Law("dcarc", dcarc_step, DcarcGains(), lambda g: AdaptiveState(tuple(g.theta_hat_0))),
}


def get_law(name: str, gain_scale: float = 1.0) -> Law:
    """The law by name; `gain_scale` != 1 rescales its bandwidth (see gains.rescaled)."""
    try:
        law = LAWS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(LAWS)}") from None
    if gain_scale != 1.0:
        from dataclasses import replace

        law = replace(law, gains=rescaled(law.gains, gain_scale))
    return law

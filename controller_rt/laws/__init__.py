"""The paper's control laws, pure functions: (gains, state, q, q', reference, Ts) -> (u, state', errors).

A registry by name, so the CLI and every role pick a law with the same string.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Callable

from hil.errors import ConfigError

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


def get_law(name: str, gain_scale: float = 1.0, gains=None) -> Law:
    """The law by name; `gains` (the law's gains dataclass) replaces the paper's; `gain_scale`
    != 1 rescales the bandwidth (see gains.rescaled)."""
    try:
        law = LAWS[name]
    except KeyError:
        raise ConfigError(f"unknown controller {name!r}; choose one of {', '.join(LAWS)}") from None
    if gains is not None:
        if type(gains) is not type(law.gains):
            raise ConfigError(f"gains of type {type(gains).__name__} do not fit {name} ({type(law.gains).__name__})")
        law = replace(law, gains=gains)
    if gain_scale != 1.0:
        law = replace(law, gains=rescaled(law.gains, gain_scale))
    return law

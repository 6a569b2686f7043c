"""`hil build`: everything the bench compiles, into its cache, once: the gantry FMUs, the C
libraries (hostbus, the SocketCAN interface, the rings, both roles' cyclic loops) and the laws
compiled by numba. A run finds them there; `make setup` runs this, so that the first realtime
run (and a test VM, whose home is read-only) pays for no compile."""
from __future__ import annotations

import argparse
import time


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", action="store_true", help="print nothing on success")


def run(args) -> int:
    from controller_rt import native as controller_native
    from controller_rt.laws import LAWS
    from controller_rt.laws.compiled import compile_law
    from hil import native
    from hil.can import canio, hostbus
    from hil.rt import ring
    from plant_fmu import native as plant_native
    from plant_fmu.build import ensure_fmu

    say = (lambda *_: None) if args.quiet else print
    t0 = time.monotonic()
    for fmi in (2, 3):
        say(f"FMU (FMI {fmi}): {ensure_fmu(fmi)}")
    for name, sources in (("hostbus", hostbus.SOURCES), ("socketcan", canio.SOURCES), ("ring", ring.SOURCES),
                          ("controller_cycle", controller_native.SOURCES), ("plant_cycle", plant_native.SOURCES)):
        say(f"{name}: {native.build(name, sources)}")
    for name, law in LAWS.items():
        compile_law(law)
        say(f"law {name}: compiled")
    say(f"built in {time.monotonic() - t0:.1f} s")
    return 0

"""Every command pays only for what it runs: building the CLI's parser (`hil --help`, `hil
COMMAND --help`, the CLI reference) and starting a role import no plotting, JIT, telemetry,
Dask, Arrow or FMU library."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

HEAVY = ("matplotlib", "numba", "zenoh", "dask", "distributed", "pyarrow", "rerun", "foxglove", "fmpy", "mcap")


def loaded_after(code: str) -> list[str]:
    """The HEAVY modules a fresh interpreter has loaded after running `code`."""
    probe = code + f"\nimport json, sys\nprint(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("code", [
    "from hil.cli import build_parser; build_parser()",
    "from controller_rt.__main__ import build_parser; build_parser()",
    "from plant_fmu.__main__ import build_parser; build_parser()",
])
def test_building_a_parser_loads_no_heavy_library(code):
    assert loaded_after(code) == []


def test_the_probe_sees_a_heavy_import():
    # the check can fail: a module that imports matplotlib is seen
    assert loaded_after("import matplotlib") == ["matplotlib"]


# `hil --help` lists the commands that live in modules of their own without importing them (nor
# numpy, which most of them do): their arguments are built for the command that is run
COMMAND_MODULES = ("numpy", "hil.experiments.bench", "hil.experiments.tune", "hil.experiments.study",
                   "hil.experiments.fault_matrix", "hil.telemetry.logger", "plant_fmu.build")


@pytest.mark.parametrize("argv,absent", [(["--help"], HEAVY + COMMAND_MODULES),
                                         (["bench", "--help"], HEAVY + COMMAND_MODULES[2:])])
def test_hil_help_runs_without_them(argv, absent):
    out = subprocess.run([sys.executable, "-c", "import sys\nfrom hil.cli import main\n"
                          f"try:\n    main({argv!r})\nexcept SystemExit:\n    pass\n"
                          f"print('LOADED', [m for m in {absent!r} if m in sys.modules])"],
                         capture_output=True, text=True, timeout=120)
    assert f"usage: hil {argv[0] if argv[0] != '--help' else ''}".rstrip() in out.stdout
    assert "LOADED []" in out.stdout, out.stdout[-300:]


ROLE_FREE = ("matplotlib", "pandas", "pyarrow", "dask", "distributed", "rerun", "foxglove")


def test_a_role_loads_no_plotting_dataframe_campaign_or_viewer_library():
    # a role process: its command, its class and the cycle's modules (zenoh and numba it does use)
    code = ("import controller_rt.__main__, controller_rt.controller, plant_fmu.__main__, plant_fmu.plant\n"
            "import sys, json\n"
            f"print(json.dumps([m for m in {ROLE_FREE!r} if m in sys.modules]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []

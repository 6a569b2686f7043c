"""The paper's 18 cases, in the reference and in lockstep over hostbus, against the committed
golden table tests/golden/paper.json (made by scripts/golden-paper, whose functions run the cases
here too). tests/test_paper.py holds the paper's claims, with their margins; this file holds every
figure to 1e-9 relative, which the claims' margins would let a regression through."""
import dataclasses
import importlib.machinery
import importlib.util
import math
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from hil.config import RunConfig
from hil.experiments.paper import case_name, paper_cases

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "golden-paper"


def _load_script():
    # the generator is a script (no .py): loaded by path, so that the test runs what made the table
    loader = importlib.machinery.SourceFileLoader("golden_paper", str(SCRIPT))
    module = importlib.util.module_from_spec(importlib.util.spec_from_loader(loader.name, loader))
    loader.exec_module(module)
    return module


golden_paper = _load_script()
GOLDEN = golden_paper.load_golden()
CASES = [case_name(cfg) for cfg in paper_cases(RunConfig())]
slow = pytest.mark.slow


@pytest.fixture(scope="module")
def fresh(paper_run):
    """Both tables run afresh: the reference is `hil paper`'s results.json (the session's run,
    which test_paper.py's claims read too), the lockstep runs here, in a thread beside it where
    `hil paper` has not run yet, two cases at a time (all in virtual time, so no run depends on
    another's timing)."""
    with ThreadPoolExecutor(1) as pool:
        lockstep = pool.submit(golden_paper.run_lockstep, GOLDEN["lockstep"]["duration_s"], workers=2)
        _, results = paper_run
        reference = {case: golden_paper.index_figures(indexes) for case, indexes in results.items()}
        return {"reference": reference, "lockstep": lockstep.result()}


def _failure(path: str, case: str, lines: list[str]) -> str:
    here, recorded = golden_paper.environment(), GOLDEN["environment"]
    moved = {k: (recorded.get(k), v) for k, v in here.items() if recorded.get(k) != v}
    text = [f"{path} {case}: {len(lines)} figure(s) differ from tests/golden/paper.json "
            f"beyond {GOLDEN['rtol']:g} relative:", *lines[:12]]
    if len(lines) > 12:
        text.append(f"... and {len(lines) - 12} more")
    if moved:
        text.append(f"the build differs from the one the table was made on (recorded, here): {moved}")
    text.append(f"A deliberate change of a law, the plant or the indexes: regenerate the table with "
                f"`{golden_paper.COMMAND}` and review its diff.")
    return "\n".join(text)


def test_the_table_holds_the_18_cases_of_both_paths():
    assert len(CASES) == 18
    for path in ("reference", "lockstep"):
        assert sorted(GOLDEN[path]["cases"]) == sorted(CASES), path
    assert GOLDEN["reference"]["duration_s"] == RunConfig().duration  # hil paper's 6.5 s
    assert GOLDEN["lockstep"]["equals_reference"] is True
    assert GOLDEN["rtol"] == golden_paper.RTOL == 1e-9
    for key in ("command", "reference", "lockstep", "tolerance", "scope"):
        assert GOLDEN["how"][key], key


@slow
@pytest.mark.parametrize("path", ["reference", "lockstep"])
@pytest.mark.parametrize("case", CASES)
def test_each_figure_equals_the_golden_table(fresh, path, case):
    lines = golden_paper.differences(fresh[path][case], GOLDEN[path]["cases"][case], GOLDEN["rtol"])
    assert not lines, _failure(path, case, lines)


@slow
def test_one_gain_changed_by_one_part_per_million_fails_the_table(tmp_path):
    """The tolerance catches the smallest change of a law that matters: K_eps of the x axis of
    DCARC (circle, set 1) times 1 + 1e-6, through a gains file as `hil tune` writes them."""
    from controller_rt.laws.gains import DcarcGains
    from controller_rt.laws.gains_file import write_gains
    from hil.experiments.reference import run_reference
    from hil.indexes import compute_indexes

    paper = DcarcGains()
    changed = dataclasses.replace(paper, K_eps=(paper.K_eps[0] * (1 + 1e-6), paper.K_eps[1]))
    cfg = RunConfig(controller="dcarc", contour="circle", set=1,
                    gains=str(write_gains(tmp_path / "k_eps.toml", "dcarc", RunConfig().period, changed)))
    got = golden_paper.index_figures(compute_indexes(run_reference(cfg), cfg.contour))
    lines = golden_paper.differences(got, GOLDEN["reference"]["cases"]["dcarc-circle-set1"], GOLDEN["rtol"])
    assert len(lines) >= 5, lines


def test_the_comparison_holds_each_kind_of_figure_to_its_rule():
    diff = golden_paper.differences
    g = {"a": 2.0, "n": 100, "nan": float("nan"), "none": None, "u": [1.0, 0.0], "w": {"b": 1.0}}
    assert diff({"a": 2.0 * (1 + 0.9e-9), "n": 100, "nan": float("nan"), "none": math.nan, "u": [1.0, 0.0],
                 "w": {"b": 1.0}}, g) == []
    assert diff({**g, "a": 2.0 * (1 + 1.1e-9)}, g) == [f"a: {2.0 * (1 + 1.1e-9)!r}, golden 2.0 (relative 1.10e-09 > 1e-09)"]
    assert diff({**g, "n": 101}, g) == ["n: 101, golden 100 (exact)"]
    assert diff({**g, "n": 100.0}, g) == ["n: 100.0, golden 100 (exact)"]
    assert diff({**g, "nan": 1.0}, g) == ["nan: 1.0, golden NaN"]
    assert diff({**g, "u": [1.0, 1e-300]}, g) == ["u[1]: 1e-300, golden 0.0 (relative inf > 1e-09)"]
    assert diff({**g, "u": [1.0]}, g) == ["u: [1.0], golden [1.0, 0.0]"]
    assert diff({**g, "a": float("nan")}, g) == ["a: nan, golden 2.0"]
    assert diff({k: v for k, v in g.items() if k != "w"} | {"x": 1}, g) == ["w: missing", "x: not in the golden table"]

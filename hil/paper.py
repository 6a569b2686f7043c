"""`hil paper`: the paper's 18 cases (3 controllers x 2 contours x 3 sets), tables and figures."""
from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import replace
from pathlib import Path

from .config import CONTOUR_NAMES, CONTROLLERS, SETS, RunConfig
from .reference import resolve_fmu, run_reference, write_run

TRACE_DECIMATION = 5  # figures keep every 5th sample (1 ms)
SET_TITLES = {1: "set 1 (no load)", 2: "set 2 (5.2 kg payload)", 3: "set 3 (0.6 V step on y, 1.86-4.86 s)"}


def case_name(cfg: RunConfig) -> str:
    return f"{cfg.controller}-{cfg.contour}-set{cfg.set}"


def _run_case(cfg: RunConfig, out: str) -> tuple[str, dict, dict]:
    cycles = run_reference(cfg)
    indexes = write_run(Path(out) / case_name(cfg), cfg, cycles, keep_cycles=False)
    sl = slice(None, None, TRACE_DECIMATION)
    trace = {"t": cycles["t"][sl].copy(), "eps_c": cycles["eps_c"][sl].copy()}
    return case_name(cfg), indexes, trace


def paper_cases(base: RunConfig) -> list[RunConfig]:
    return [replace(base, controller=c, contour=k, set=s)
            for k in CONTOUR_NAMES for s in SETS for c in CONTROLLERS]


def run_paper(base: RunConfig, out: Path, jobs: int | None = None, console=None) -> dict:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn, TextColumn

    out.mkdir(parents=True, exist_ok=True)
    base = replace(base, fmu=resolve_fmu(base))  # build once, before the workers start
    cases = paper_cases(base)
    jobs = jobs or min(len(cases), os.cpu_count() or 1)
    results, traces = {}, {}
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console) as bar:
        task = bar.add_task("paper cases", total=len(cases))
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = [pool.submit(_run_case, cfg, str(out)) for cfg in cases]
            for fut in as_completed(futures):
                name, indexes, trace = fut.result()
                results[name] = indexes
                traces[name] = trace
                bar.update(task, advance=1, description=f"done {name}")
    ordered = {case_name(c): results[case_name(c)] for c in cases}
    (out / "results.json").write_text(json.dumps(ordered, indent=2, sort_keys=True) + "\n")
    for number, contour in ((1, "circle"), (2, "ellipse")):
        (out / f"table{number}.md").write_text(paper_table(ordered, contour, number))
    write_figures(out, traces)
    return ordered


def paper_table(results: dict, contour: str, number: int) -> str:
    """Laid out like the paper's Tables I/II: per set, each controller's indexes, first period."""
    title = {"circle": "CIRCULAR", "ellipse": "ELLIPTICAL"}[contour]
    lines = [f"## Table {'I' * number}: {title} CONTOURING RESULTS (simulated)", "",
             "Over the first contour period, as in the paper; the `settled` columns are t >= 0.5 s.", "",
             "| set | controller | εc,rms [µm] | εcM [µm] | ux,rms [V] | uy,rms [V] "
             "| settled εc,rms [µm] | settled εcM [µm] | true εc,rms [µm] |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s in SETS:
        for c in CONTROLLERS:
            r = results[f"{c}-{contour}-set{s}"]
            fp, st = r["first_period"], r["settled"]
            lines.append(f"| {s} | {c.upper()} | {fp['ec_rms_um']:.2f} | {fp['ec_max_um']:.2f} "
                         f"| {fp['u_rms_V'][0]:.3f} | {fp['u_rms_V'][1]:.3f} "
                         f"| {st['ec_rms_um']:.2f} | {st['ec_max_um']:.2f} | {fp['true_ec_rms_um']:.2f} |")
    return "\n".join(lines) + "\n"


def write_figures(out: Path, traces: dict) -> None:
    from .plots import contour_error, contour_xy

    fig = 3
    for contour in CONTOUR_NAMES:
        contour_xy(out / f"fig{fig}_{contour}_xy_set1.png", contour,
                   {c: traces[f"{c}-{contour}-set1"] for c in CONTROLLERS})
        fig += 1
        for s in SETS:
            contour_error(out / f"fig{fig}_{contour}_error_set{s}.png",
                          f"{contour}: contour error, {SET_TITLES[s]}",
                          {c: traces[f"{c}-{contour}-set{s}"] for c in CONTROLLERS})
            fig += 1

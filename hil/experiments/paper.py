"""`hil paper`: the paper's 18 cases (3 controllers x 2 contours x 3 sets), tables and figures.

The cases are a campaign (campaigns/paper.toml) run by hil.experiments.campaigns on Dask.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from hil.config import CONTOUR_NAMES, CONTROLLERS, PAPER_PERIOD_S, SETS, RunConfig
from hil.errors import RunError
from hil.experiments.campaigns.engine import run_campaign
from hil.experiments.campaigns.schema import Campaign, Gains, Plant, load_campaign
from hil.plots import contour_error, contour_xy

TRACE_DECIMATION = 5  # figures keep every 5th sample (1 ms)
PAPER_CAMPAIGN = Path(__file__).resolve().parents[2] / "campaigns" / "paper.toml"
SET_TITLES = {1: "set 1 (no load)", 2: "set 2 (5.2 kg payload)", 3: "set 3 (0.6 V step on y, 1.86-4.86 s)"}


def case_name(cfg: RunConfig) -> str:
    return f"{cfg.controller}-{cfg.contour}-set{cfg.set}"


def paper_cases(base: RunConfig) -> list[RunConfig]:
    return [replace(base, controller=c, contour=k, set=s)
            for k in CONTOUR_NAMES for s in SETS for c in CONTROLLERS]


def paper_campaign(base: RunConfig) -> Campaign:
    """campaigns/paper.toml with the command line's run options (duration, period, FMU, plant
    parameters, gains, pipeline) in place of the file's."""
    campaign = load_campaign(PAPER_CAMPAIGN)
    if base.gain_scale == 1.0:
        gains = Gains("paper", 1.0)
    elif base.gain_scale == PAPER_PERIOD_S / base.period:
        gains = Gains("rescaled", None)
    else:
        gains = Gains(f"x{base.gain_scale:g}", base.gain_scale)
    return replace(campaign, duration=base.duration, period=(base.period,), pipeline=(base.pipeline,),
                   gains=(gains,), fmu=str(Path(base.fmu).resolve()) if base.fmu else None, fmi=base.fmi_version,
                   plant=(Plant("nominal", dict(base.plant_parameters)),), trace_decimation=TRACE_DECIMATION,
                   case_dirs=True)


def run_paper(base: RunConfig, out: Path, jobs: int | None = None, console=None, scheduler: str = "local") -> dict:
    """The paper's 18 cases as a campaign (campaigns/paper.toml) on Dask, then results.json,
    tables I and II and figs. 3-10 from the stored cases."""
    campaign = paper_campaign(base)
    result = run_campaign(campaign, out, scheduler=scheduler, workers=jobs, fresh=True, console=console,
                          command=" ".join(["hil", "paper", "--out", str(out)]))
    if result.failed:
        errors = "; ".join(f"{r['id']}: {(r.get('error') or '').splitlines()[0]}" for r in result.rows
                           if r["outcome"] != "ok")
        raise RunError(f"hil paper: {len(result.failed)} case(s) failed: {errors}")
    cases = {c.id: c for c in result.cases}
    ordered = {}
    for cfg in paper_cases(base):
        name = case_name(cfg)
        rec = result.records[name]
        indexes = dict(rec["indexes"])
        config = dict(cases[name].config)
        config["fmu"] = rec.get("fmu") or config["fmu"]
        indexes["config"] = config
        ordered[name] = indexes
    (out / "results.json").write_text(json.dumps(ordered, indent=2, sort_keys=True) + "\n")
    for number, contour in ((1, "circle"), (2, "ellipse")):
        (out / f"table{number}.md").write_text(paper_table(ordered, contour, number))
    write_figures(out, {name: result.store.trace(name) for name in ordered})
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

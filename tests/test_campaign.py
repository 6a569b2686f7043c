"""`hil campaign` on Dask: the schema and its errors, the safe criteria, the plant draws, the table
against a separately started scheduler with two workers, a worker killed mid-campaign, --resume
after an interrupt, loopback-only listeners, and bus cases held to a bench resource.

Cases are short (0.8-2 s of simulated time) so each test takes seconds; every wait is bounded."""
from __future__ import annotations

import ast
import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

from controller_rt.laws.gains import THETA_MAX, THETA_MIN
from hil.children import ROOT, python_env
from hil.cli import main
from hil.errors import ConfigError
from hil.experiments.campaigns.criteria import compile_expr, evaluate, index_columns
from hil.experiments.campaigns.report import rerun_argv
from hil.experiments.campaigns.schema import FMU_PARAMETERS, load_campaign, plan
from hil.experiments.campaigns.store import write_table

BIN = Path(sys.executable).parent
VOLATILE = {"wall_s", "worker", "host"}  # where and how long a case ran: the only columns allowed to differ
WAIT_S = 120.0

DRAWN = """
[campaign]
name = "t"
duration = {duration}

[axes]
controller = ["pid", "arc"]
contour = ["circle", "ellipse"]

[draws]
plants = {plants}
seed = 11
payload_kg = [0.0, 5.2]
friction_scale = [0.5, 1.5]
cogging_scale = [0.0, 2.0]

[[criteria]]
name = "ARC halves PID"
expr = "arc.settled.ec_rms_um <= 0.5 * pid.settled.ec_rms_um"

[[criteria]]
name = "ARC within 5 um"
expr = "case.settled.within_5um_fraction >= 0.9"
where = {{controller = ["arc"]}}
"""


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def table(out: Path) -> dict[str, dict]:
    rows = pq.read_table(out / "table.parquet").to_pylist()
    ids = [r["id"] for r in rows]
    assert len(ids) == len(set(ids)), "a case appears twice"
    return {r["id"]: {k: v for k, v in r.items() if k not in VOLATILE} for r in rows}


def child(argv, log: Path, **kw) -> subprocess.Popen:
    with open(log, "w") as f:
        return subprocess.Popen([str(a) for a in argv], stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT,
                                env=python_env(DASK_LOGGING__DISTRIBUTED="warning"), cwd=ROOT,
                                start_new_session=True, **kw)


def stop(procs) -> None:
    """SIGTERM our children's process groups (by PID), SIGKILL what is left, reap."""
    for p in procs:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
    end = time.monotonic() + 10
    for p in procs:
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(timeout=max(0.1, end - time.monotonic()))
    for p in procs:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(timeout=5)


def wait_until(cond, timeout=WAIT_S, what="condition", poll=0.02):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = cond()
        if v:
            return v
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


def descendants(pids) -> set[int]:
    """The PIDs of these processes and all their descendants (from /proc)."""
    parent = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            with contextlib.suppress(OSError, IndexError, ValueError):
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
    out, todo = set(), list(pids)
    while todo:
        p = todo.pop()
        if p in out:
            continue
        out.add(p)
        todo.extend(c for c, pp in parent.items() if pp == p)
    return out


def listeners(pids: set[int]) -> list[tuple[str, int]]:
    """(local address, pid) of every listening TCP socket of these processes (`ss -tlnpH`)."""
    text = subprocess.run(["ss", "-tlnpH"], capture_output=True, text=True, timeout=10, check=True).stdout
    found = []
    for line in text.splitlines():
        fields = line.split()
        for pid in map(int, re.findall(r"pid=(\d+)", line)):
            if pid in pids:
                found.append((fields[3], pid))
    return found


def assert_loopback(found):
    assert found, "no listening socket found for the cluster: the check would prove nothing"
    bad = [(a, p) for a, p in found if not (a.startswith("127.") or a.startswith("[::1]"))]
    assert not bad, f"listening beyond loopback: {bad}"


@pytest.fixture(scope="module")
def drawn_file(tmp_path_factory):
    return write(tmp_path_factory.mktemp("campaign") / "drawn.toml", DRAWN.format(duration=0.8, plants=2))


@pytest.fixture(scope="module")
def local_run(drawn_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "out"
    rc = main(["campaign", str(drawn_file), "--workers", "2", "--out", str(out)])
    assert rc in (0, 1)  # 1: a criterion failed, which is a result, not an error
    return out, rc


@pytest.fixture
def dask_cluster(tmp_path):
    """A `dask scheduler` and two `dask worker` processes on 127.0.0.1, stopped by PID afterwards."""
    procs = []
    try:
        sched_file = tmp_path / "scheduler.json"
        procs.append(child([BIN / "dask", "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                            "--dashboard-address", "127.0.0.1:0",
                            "--scheduler-file", sched_file], tmp_path / "scheduler.log"))
        wait_until(lambda: sched_file.exists() and sched_file.stat().st_size > 0, 60, "the scheduler file")
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:"), address
        for i in range(2):
            procs.append(child([BIN / "dask", "worker", address, "--host", "127.0.0.1", "--nthreads", "1",
                                "--no-dashboard", "--dashboard-address", "127.0.0.1:0", "--name", f"w{i}"], tmp_path / f"worker{i}.log"))
        from distributed import Client

        with Client(address, timeout=30) as c:
            c.wait_for_workers(2, timeout=60)
        yield address, procs
    finally:
        stop(procs)


# --------------------------------------------------------------------------- schema and criteria

BAD = [
    ("unknown-top", "[axis]\ncontroller = ['pid']\n", "axis: unknown field (did you mean 'axes'?)"),
    ("unknown-axis", "[axes]\ncontroler = ['pid']\n", "axes.controler: unknown field (did you mean 'controller'?)"),
    ("bad-controller", "[axes]\ncontroller = ['pid', 'lqr']\n", "axes.controller[1]"),
    ("not-a-list", "[axes]\ncontour = 'circle'\n", "axes.contour: must be a list"),
    ("faults", "[campaign]\nkind = 'bus'\n[axes]\nfaults = ['drop:rpdo:0.01']\n", "axes.faults[0]"),
    ("faults-in-process", "[axes]\nfaults = ['drive_fault:at=1']\n", 'faults are injected on the bus'),
    ("bad-param", "[[axes.plant]]\nname = 'x'\ncog3_x = 0.0\n", "axes.plant[0].cog3_x"),
    ("bad-period", "[axes]\nperiod = [0.0002, 0.02]\n", "axes.period[1]"),
    ("payload-range", "[draws]\nplants = 2\npayload_kg = [5.0, 1.0]\n", "draws.payload_kg"),
    ("no-plants", "[draws]\nseed = 1\n", "draws.plants"),
    ("drawn-twice", "[[axes.plant]]\nM_x = 0.1\n[draws]\nplants = 1\n", "axes.plant[0].M_x"),
    ("code", "[[criteria]]\nexpr = \"__import__('os').system('touch PWNED')\"\n", "criteria[0].expr"),
    ("dunder", "[[criteria]]\nexpr = 'pid.__class__ < 1'\n", "criteria[0].expr"),
    ("unknown-index", "[[criteria]]\nexpr = 'arc.settled.ec_rmss_um < 1'\n", "criteria[0].expr"),
    ("not-on-axis", "[axes]\ncontroller = ['pid']\n[[criteria]]\nexpr = 'arc.settled.ec_rms_um < 1'\n",
     "criteria[0].expr"),
    ("fmi", "[campaign]\nfmi = 4\n", "campaign.fmi: 4: should be one of 2, 3"),
    ("gain-override", "[axes]\ngains = [{name = 'stiff', pid = {Kp = [1.0, 2.0]}}]\n", "axes.gains[0]"),
    ("bus-table", "[bus]\nmode = 'lockstep'\n", "bus: only for campaign.kind"),
    ("toml", "[axes\n", "not valid TOML"),
    ("no-settled-window", "[campaign]\nduration = 0.4\n[[criteria]]\nexpr = 'case.settled.ec_rms_um < 1'\n",
     "campaign.duration"),
]


@pytest.mark.parametrize("name,text,expected", BAD, ids=[b[0] for b in BAD])
def test_a_bad_file_names_the_key_and_runs_nothing(tmp_path, capsys, monkeypatch, name, text, expected):
    path = write(tmp_path / f"{name}.toml", text)
    out = tmp_path / "out"
    if name == "bad-controller":
        out.mkdir()  # an existing, empty directory stays empty
    monkeypatch.chdir(tmp_path)
    assert main(["campaign", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert expected in err, err
    assert str(path) in err
    assert not (out.exists() and any(out.iterdir())), "something was written"
    assert not (tmp_path / "PWNED").exists()


def test_criteria_are_evaluated_without_eval():
    cols = index_columns()

    def err(key, msg):
        return ConfigError(f"{key}: {msg}")

    tree, roots = compile_expr("not (arc.settled.ec_rms_um > max(1, abs(-2)) * pid.settled.ec_rms_um - 3 ** 2 / 4)"
                               " and arc.cycles >= 0 or 0", "k", err, cols, ("pid", "arc"))
    assert isinstance(tree, ast.Expression) and roots == {"arc", "pid"}
    values = {("arc", "settled.ec_rms_um"): 3.0, ("pid", "settled.ec_rms_um"): 3.0, ("arc", "cycles"): 5}
    assert evaluate(tree, lambda r, p: values[(r, p)]) is True      # not (3 > 2 * 3 - 2.25)
    values[("arc", "settled.ec_rms_um")] = 4.0
    assert evaluate(tree, lambda r, p: values[(r, p)]) is False     # 4 > 3.75
    values[("arc", "settled.ec_rms_um")], values[("pid", "settled.ec_rms_um")] = 3.0, 1.0
    assert evaluate(tree, lambda r, p: values[(r, p)]) is False     # 3 > 2 - 2.25
    with pytest.raises(ConfigError, match="mixes"):
        compile_expr("case.cycles > arc.cycles", "k", err, cols, ("pid", "arc"))
    tree, roots = compile_expr("arc.settled.ec_rms_um <= 0.5 * pid.settled.ec_rms_um", "k", err, cols, ("pid", "arc"))
    values = {("arc", "settled.ec_rms_um"): 1.0, ("pid", "settled.ec_rms_um"): 3.0}
    assert evaluate(tree, lambda r, p: values[(r, p)]) is True
    values[("arc", "settled.ec_rms_um")] = 2.0
    assert evaluate(tree, lambda r, p: values[(r, p)]) is False
    values[("arc", "settled.ec_rms_um")] = None  # a missing value never passes
    assert evaluate(tree, lambda r, p: values[(r, p)]) is False
    for bad in ("open('x')", "pid.settled.ec_rms_um[0] < 1", "(lambda: 1)() < 2", "'a' < 'b'",
                "pid.settled.ec_rms_um.__class__ < 1", "[1][0] < 2", "min < 1", "x < 1",
                "pid.settled.ec_rms_um < (y := 2)", "pid.settled.ec_rms_um % 2 < 1"):
        with pytest.raises(ConfigError):
            compile_expr(bad, "k", err, cols, ("pid", "arc"))


def test_draws_stay_inside_the_bounds_and_do_not_depend_on_the_count(tmp_path):
    small = load_campaign(write(tmp_path / "a.toml", DRAWN.format(duration=1.0, plants=3)))
    big = load_campaign(write(tmp_path / "b.toml", DRAWN.format(duration=1.0, plants=40)))
    a, b = plan(small), plan(big)
    assert [c.id for c in a] == [c.id for c in b][:len(a)]
    assert [c.config for c in a] == [c.config for c in b][:len(a)]
    for case in b:
        p, d = case.config["plant_parameters"], case.draw
        assert 0.0 <= p["payload_kg"] <= 5.2
        for i, axis in enumerate("xy"):
            total = p[f"M_{axis}"] + p["payload_kg"] / FMU_PARAMETERS["force_constant"]
            assert THETA_MIN[i] <= total <= THETA_MAX[i]
            assert total == pytest.approx(d[f"theta.M_{axis}"], abs=1e-15)
            assert THETA_MIN[2 + i] <= p[f"B_{axis}"] <= THETA_MAX[2 + i]
            assert THETA_MIN[4 + i] <= p[f"A_{axis}"] <= THETA_MAX[4 + i]
            assert 0.5 <= d[f"friction_scale_{axis}"] <= 1.5 and 0.0 <= d[f"cogging_scale_{axis}"] <= 2.0
            assert p[f"cog1_{axis}"] == pytest.approx(FMU_PARAMETERS[f"cog1_{axis}"] * d[f"cogging_scale_{axis}"])
    assert len({c.config["plant_parameters"]["M_x"] for c in b}) == 40  # 40 different plants


# --------------------------------------------------------------------------- runs

def test_local_table_summary_and_plots(local_run):
    out, rc = local_run
    t = table(out)
    assert len(t) == 8 and all(r["outcome"] == "ok" for r in t.values())
    row = t["arc-ellipse-set1-plant001"]
    assert row["seed"] == 11 and row["plant_index"] == 1 and row["settled.samples"] > 0
    for col in ("settled.ec_rms_um", "first_period.u_rms_V.x", "theta_hat_final.M_x", "param.M_x",
                "draw.payload_kg", "outcome"):
        assert col in row
    raw = pq.read_table(out / "table.parquet")
    assert raw.column("wall_s").null_count == 0 and min(raw.column("wall_s").to_pylist()) > 0
    csv = pacsv.read_csv(out / "table.csv")
    assert csv.num_rows == 8 and csv.column_names == raw.column_names
    assert len(list((out / "cases").glob("*.json"))) == 8
    summary = (out / "summary.md").read_text()
    assert "ARC halves PID" in summary and "hil reference --controller" in summary
    verdicts = re.findall(r"\*\*(PASS|FAIL)\*\*", summary)
    assert len(verdicts) == 2 and rc == (0 if verdicts == ["PASS", "PASS"] else 1)
    assert (out / "distributions.png").stat().st_size > 10_000
    assert (out / "sensitivity.png").stat().st_size > 10_000


def test_the_rerun_command_reproduces_a_case(local_run, drawn_file, tmp_path):
    out, _ = local_run
    case = next(c for c in plan(load_campaign(drawn_file)) if c.id == "arc-circle-set1-plant001")
    argv, note = rerun_argv(case, str(tmp_path / "rerun"))
    assert note is None and argv[:2] == ["hil", "reference"]
    assert main(argv[1:]) == 0
    again = json.loads((tmp_path / "rerun" / "indexes.json").read_text())
    row = table(out)[case.id]
    for key in ("ec_rms_um", "ec_max_um", "settled.ec_rms_um", "settled.ec_max_um", "true_ec_rms_um"):
        section, _, name = key.rpartition(".")
        value = again[section][name] if section else again[name]
        assert value == row[key], key  # bit for bit


def test_a_separate_scheduler_gives_the_same_table(local_run, drawn_file, dask_cluster, tmp_path):
    address, procs = dask_cluster
    out = tmp_path / "remote"
    assert main(["campaign", str(drawn_file), "--scheduler", address, "--out", str(out)]) == local_run[1]
    remote = table(out)
    assert remote == table(local_run[0])
    workers = {json.loads(p.read_text())["worker"] for p in (out / "cases").glob("*.json")}
    assert len(workers) == 2, workers  # both workers took cases
    assert_loopback(listeners(descendants([p.pid for p in procs])))


def test_a_killed_worker_loses_nothing(dask_cluster, tmp_path):
    from distributed import Client

    address, _procs = dask_cluster
    path = write(tmp_path / "kill.toml", DRAWN.format(duration=2.0, plants=1))
    out = tmp_path / "killed"
    runner = child([sys.executable, "-m", "hil.cli", "campaign", path, "--scheduler", address, "--out", out],
                   tmp_path / "campaign.log")
    try:
        with Client(address, timeout=30) as c:
            def executing():
                assert runner.poll() is None, (tmp_path / "campaign.log").read_text()
                found = c.run(lambda dask_worker: (os.getpid(), [str(ts.key) for ts in dask_worker.state.executing]))
                return next(((a, pid, keys[0]) for a, (pid, keys) in found.items() if keys), None)

            addr, pid, key = wait_until(executing, 60, "a case to start on a worker", poll=0.01)
            os.kill(pid, signal.SIGKILL)
        runner.wait(timeout=WAIT_S)
    finally:
        stop([runner])
    assert runner.returncode in (0, 1), (tmp_path / "campaign.log").read_text()
    killed = table(out)
    assert len(killed) == 4 and all(r["outcome"] == "ok" for r in killed.values())
    case_id = re.match(r"hil-case-(.*)-[0-9a-f]{16}$", key).group(1)
    rec = json.loads((out / "cases" / f"{case_id}.json").read_text())
    assert rec["worker"] != addr and rec["pid"] != pid, "the killed case must have been computed again"
    calm = tmp_path / "calm"
    assert main(["campaign", str(path), "--workers", "2", "--out", str(calm)]) in (0, 1)
    assert killed == table(calm)


def test_resume_after_an_interrupt_runs_only_the_missing_cases(tmp_path, capsys):
    path = write(tmp_path / "resume.toml", DRAWN.format(duration=1.0, plants=4))
    out = tmp_path / "out"
    runner = child([sys.executable, "-m", "hil.cli", "campaign", path, "--workers", "2", "--out", out],
                   tmp_path / "first.log")
    try:
        wait_until(lambda: len(list((out / "cases").glob("*.json"))) >= 3 if (out / "cases").is_dir() else False,
                   WAIT_S, "three stored cases", poll=0.005)
        runner.send_signal(signal.SIGINT)
        runner.wait(timeout=60)
    finally:
        stop([runner])
    assert runner.returncode == 130, (tmp_path / "first.log").read_text()
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in (out / "cases").glob("*.json")}
    assert 3 <= len(before) < 16, len(before)
    assert main(["campaign", str(path), "--workers", "2", "--out", str(out)]) == 2  # refused without --resume
    assert "--resume" in capsys.readouterr().err
    assert main(["campaign", str(path), "--workers", "2", "--resume", "--out", str(out)]) in (0, 1)
    timing = json.loads((out / "campaign.json").read_text())["timing"]
    assert timing["skipped"] == len(before) and timing["ran"] == 16 - len(before)
    after = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in (out / "cases").glob("*.json")}
    assert len(after) == 16 and all(after[n] == before[n] for n in before), "a stored case was run again"
    assert len(table(out)) == 16


def test_the_local_cluster_listens_on_loopback_only(tmp_path):
    path = write(tmp_path / "listen.toml", DRAWN.format(duration=1.0, plants=3))
    runner = child([sys.executable, "-m", "hil.cli", "campaign", path, "--workers", "2", "--out", tmp_path / "out"],
                   tmp_path / "campaign.log")
    try:
        # the scheduler, two workers and their nannies: at least three listeners once it runs
        found = wait_until(lambda: (lambda f: f if len(f) >= 3 else None)(listeners(descendants([runner.pid]))),
                           60, "the local cluster's listeners", poll=0.05)
        assert_loopback(found)
        runner.wait(timeout=WAIT_S)
    finally:
        stop([runner])
    assert runner.returncode in (0, 1)


BUS = """
[campaign]
kind = "bus"
duration = 0.3
[axes]
controller = ["pid", "dcarc"]
[bus]
interface = "udp_multicast"
mode = "lockstep"
"""


@pytest.mark.skipif(os.geteuid() != 0, reason="udp_multicast needs a network namespace (root)")
def test_bus_cases_hold_the_bench_resource(tmp_path):
    from hil.config import RunConfig
    from hil.experiments.reference import run_reference
    from hil.indexes import compute_indexes

    path = write(tmp_path / "bus.toml", BUS)
    out = tmp_path / "out"
    main(["campaign", str(path), "--workers", "2", "--out", str(out)])
    t = table(out)
    assert all(r["outcome"] == "ok" for r in t.values()), [r["error"] for r in t.values()]
    recs = [json.loads(p.read_text()) for p in (out / "cases").glob("*.json")]
    assert len({r["worker"] for r in recs}) == 1, "two bus cases ran on different workers: one is the bench"
    for r in recs:
        ref = compute_indexes(run_reference(RunConfig(controller=r["params"]["controller"], duration=0.3)), "circle")
        assert r["indexes"]["ec_rms_um"] == pytest.approx(ref["ec_rms_um"], abs=1e-9)


def test_bus_cases_need_a_bench_worker(dask_cluster, tmp_path, capsys):
    """Workers started without --resources bench=1: the campaign stops before running anything and
    says how to start one."""
    address, _ = dask_cluster
    out = tmp_path / "out"
    assert main(["campaign", str(write(tmp_path / "bus.toml", BUS)), "--scheduler", address, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--resources bench=1" in err and f"dask worker {address}" in err, err
    assert not out.exists()


FAULTS = """
[campaign]
kind = "bus"
duration = 0.3
[axes]
controller = ["arc"]
faults = ["none", "drive_fault:at=0.1", "drop:frames=TPDO,at=0.1,burst=3 + payload_step:at=0.15,kg=3"]
[bus]
interface = "hostbus"
mode = "lockstep"
"""


def test_a_fault_sweep_runs_each_fault_as_a_case(tmp_path):
    out = tmp_path / "out"
    main(["campaign", str(write(tmp_path / "faults.toml", FAULTS)), "--workers", "1", "--out", str(out)])
    t = table(out)
    assert len(t) == 3 and all(r["outcome"] == "ok" for r in t.values()), [r["error"] for r in t.values()]
    recs = {r["params"]["faults"]: r for r in (json.loads(p.read_text()) for p in (out / "cases").glob("*.json"))}
    assert recs["none"]["indexes"]["outcome"] == "completed" and "faults" not in recs["none"]["indexes"]
    stopped = recs["drive_fault:at=0.1"]["indexes"]
    assert stopped["outcome"] == "fault" and stopped["faults"]["faults"][0]["detected"]
    both = recs["drop:frames=TPDO,at=0.1,burst=3 + payload_step:at=0.15,kg=3"]["indexes"]
    assert both["outcome"] == "completed" and [f["kind"] for f in both["faults"]["faults"]] == ["drop", "payload_step"]


def test_the_table_is_the_same_as_csv_and_as_parquet_and_csv_alone_without_pyarrow(tmp_path, monkeypatch):
    rows = [{"id": "a", "set": 1, "ec": 0.5, "ok": True, "error": None},
            {"id": "b", "set": 2, "ec": None, "ok": False, "error": 'a "quoted", with a comma'},
            {"id": "c", "set": 3, "ec": 0.1 + 0.2, "ok": True, "error": None}]
    assert write_table(tmp_path, rows) == [tmp_path / "table.csv", tmp_path / "table.parquet"]
    parquet = pq.read_table(tmp_path / "table.parquet").to_pylist()
    csv = pacsv.read_csv(tmp_path / "table.csv",
                         convert_options=pacsv.ConvertOptions(strings_can_be_null=True)).to_pylist()
    assert parquet == csv == rows  # floats in repr: 0.30000000000000004 comes back as it went
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # what an absent package looks like to an import
    alone = tmp_path / "alone"
    alone.mkdir()
    assert write_table(alone, rows) == [alone / "table.csv"] and not (alone / "table.parquet").exists()
    assert (alone / "table.csv").read_bytes() == (tmp_path / "table.csv").read_bytes()

"""The run configuration's one schema (hil.config), fed wrong types, missing fields, unknown
fields, out-of-range values, truncated JSON and non-JSON, through the CLI, each role's --config
and the file check: each gives a one-line error naming the file and the field, a non-zero exit,
and nothing in the output directory."""
import json
import subprocess
import sys

import pytest

from hil.config import RunConfig, schema_json
from hil.errors import ConfigError

GOOD = RunConfig(duration=0.01).to_dict()
GOOD["bus"] = {"interface": "virtual", "channel": "cfg-test"}


def _with(**changes):
    d = json.loads(json.dumps(GOOD))
    for k, v in changes.items():
        if v is KeyError:
            d.pop(k)
        else:
            d[k] = v
    return json.dumps(d)


BAD_FILES = {
    "wrong type": (_with(period="abc"), "period: 'abc'"),
    "wrong type in a list": (_with(node_ids=["one"]), "node_ids[0]: 'one'"),
    "bool for a number": (_with(duration=True), "duration: True"),
    "missing field": (_with(controller=KeyError), "controller: missing"),
    "unknown field": (_with(perid=0.001), "perid: unknown field (did you mean 'period'?)"),
    "unknown nested field": (_with(bus={"interfase": "virtual"}), "bus.interfase: unknown field (did you mean 'interface'?)"),
    "out of range": (_with(period=0.5), "period: 0.5: Input should be less than or equal to 0.01"),
    "not one of": (_with(controller="lqr"), "unknown controller 'lqr'"),
    "bad envelope": (_with(envelope={"speed_mps": -2.0}), "envelope.speed_mps: -2.0"),
    "truncated JSON": (_with()[:40], "cannot read the run configuration"),
    "not JSON": ("controller = 'pid'\n", "cannot read the run configuration"),
    "not an object": ("[1, 2, 3]", "must be a JSON object"),
}


def _run(argv, tmp_path):
    return subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True, timeout=120,
                          cwd=tmp_path)


@pytest.mark.parametrize("case", sorted(BAD_FILES))
@pytest.mark.parametrize("entry", ["hil.cli config", "controller_rt", "plant_fmu"])
def test_a_bad_configuration_file_is_one_clear_line_and_writes_nothing(tmp_path, case, entry):
    text, expected = BAD_FILES[case]
    path = tmp_path / "config.json"
    path.write_text(text)
    out = tmp_path / "out"
    argv = [*entry.split(), str(path)] if entry.startswith("hil") else [entry, "--config", str(path), "--out", str(out)]
    r = _run(argv, tmp_path)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and str(path) in lines[0] and expected in lines[0], r.stderr
    assert not out.exists()


@pytest.mark.parametrize("args,expected", [
    (["--period", "0.5"], "period: 0.5"),
    (["--duration", "-1"], "duration: -1.0"),
    (["--period", "abc"], "invalid float value: 'abc'"),
    (["--set", "4"], "invalid choice: 4"),
    (["--param", "cog1_x"], "NAME=NUMBER"),
    (["--nodes", "1,x"], "--nodes: '1,x'"),
])
def test_bad_command_line_values_are_one_clear_line_and_write_nothing(tmp_path, args, expected):
    out = tmp_path / "out"
    r = _run(["hil.cli", "run", *args, "--out", str(out)], tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert expected in r.stderr, r.stderr
    assert not out.exists()


def test_the_schema_has_the_type_range_unit_and_default_of_every_field():
    run = schema_json()["run"]["properties"]
    assert set(run) == set(GOOD)
    assert run["period"]["unit"] == "s" and run["period"]["maximum"] == 0.01 and run["period"]["default"] == 0.0002
    assert run["mode"]["enum"] == ["lockstep", "realtime"]
    for name, prop in run.items():
        assert prop.get("description"), name
    assert schema_json()["bus"]["properties"]["bitrate"]["unit"] == "bit/s"


def test_a_good_file_passes_and_every_problem_is_named_at_once():
    assert RunConfig.from_dict(json.loads(_with())).duration == 0.01
    with pytest.raises(ConfigError) as exc:
        RunConfig.from_dict({"period": "abc", "perid": 1, "set": 9})
    text = str(exc.value)
    assert "period: 'abc'" in text and "perid: unknown field" in text and "set: 9" in text


def test_an_envelope_with_ranges_survives_the_config_file(tmp_path):
    """JSON has no tuples: the x/y ranges come back as lists from the file hil run writes, and the
    roles must accept them (they refused them, so a run with its own ranges could not start)."""
    import json

    from hil.config import RunConfig, load_config

    cfg = RunConfig(envelope={"x_range_m": (-0.2, 0.2), "y_range_m": (0.0, 0.4)})
    path = tmp_path / "config.json"
    path.write_text(json.dumps(cfg.to_dict()))
    assert tuple(load_config(path).envelope["x_range_m"]) == (-0.2, 0.2)


def test_check_names_the_file_and_the_section_and_validates_a_nested_dataclass():
    from hil.drives import AxisDrive, FactorGroup
    from hil.schema import bad_value_message, check, unknown_field_message

    assert unknown_field_message("perid", ["period", "mode"]) == "unknown field (did you mean 'period'?)"
    assert unknown_field_message("zzz", ["period", "mode"]) == "unknown field (known: period, mode)"
    assert bad_value_message((1.0, 2.0), "too long") == "[1.0, 2.0]: too long"  # as the file's list
    given = check(AxisDrive, {"rated_force_N": 2, "factor_group": {"feed": 5}}, where="f.toml", section="[x]")
    assert given == {"rated_force_N": 2.0, "factor_group": FactorGroup(feed=5)}
    with pytest.raises(ConfigError) as exc:
        check(AxisDrive, {"rated_force_N": 0.0, "factor_group": {"fed": 5}}, where="f.toml", section="[x]")
    assert str(exc.value) == ("f.toml: [x].rated_force_N: 0.0: Input should be greater than 0; "
                              "[x].factor_group.fed: unknown field (did you mean 'feed'?)")
    with pytest.raises(ConfigError, match=r"^f.toml: \[x\]: expected an object of fields, got list$"):
        check(AxisDrive, [], where="f.toml", section="[x]")


@pytest.mark.parametrize("argv", [["hil.cli", "run", "--duration", "0.01"], ["hil.cli", "reference", "--duration", "0.01"],
                                  ["hil.cli", "bench", "--fidelity", "--runs", "1"]])
@pytest.mark.parametrize("where", ["file", "below a file"])
def test_an_output_directory_in_the_way_of_a_file_is_one_clear_line(tmp_path, argv, where):
    blocker = tmp_path / "taken"
    blocker.write_text("not a directory\n")
    out = blocker if where == "file" else blocker / "out"
    r = _run([*argv, "--out", str(out)], tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if "error" in ln]  # `hil run` says its bus first
    assert len(lines) == 1 and str(blocker) in lines[0] and "where a directory is wanted" in lines[0], r.stderr
    assert blocker.read_text() == "not a directory\n"

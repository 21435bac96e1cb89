"""Lab conventions on every command: ``--limits`` read as TOML or JSON by one reader, ``--workers``
meaning exactly N workers (at most one per job), ``sweep --progress``."""

import argparse
import json

import pytest

from submodels import PedalParams
from submodels.errors import InputError
from submodels.io import read_mapping
from submodels.subject import ModelFile, SubjectModel
from workbench import pipeline, sweep
from workbench.commands import deploy, robot_check, robot_sim
from workbench.commands import sweep as sweep_command
from workbench.robot.safety import SafetyLimits
from workbench.robot.server import RobotLimits
from workbench.workspace import SubjectWorkspace


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


# -- --limits: TOML and JSON, one reader ----------------------------------------------------------
def test_read_mapping_reads_toml_and_json_alike(tmp_path):
    toml = _write(tmp_path, "a.toml", 'schema = "dammrl.safety/1"\nangle_max_deg = 20.0\nframes = 3\n')
    js = _write(tmp_path, "a.JSON", json.dumps({"schema": "dammrl.safety/1", "angle_max_deg": 20.0, "frames": 3}))
    assert read_mapping(toml) == read_mapping(js) == {"schema": "dammrl.safety/1", "angle_max_deg": 20.0,
                                                      "frames": 3}


@pytest.mark.parametrize("name, text, match", [
    ("a.yaml", "x: 1", r"a\.yaml: a limits file must be TOML \(\.toml\) or JSON \(\.json\), got the suffix '\.yaml'"),
    ("a.toml", "x = 1\ny = = 2\n", r"a\.toml, line 2: not a TOML file"),
    ("a.json", "[1, 2]", r"a\.json: a limits file must hold one JSON object, got list"),
    ("a.json", '{"x": NaN}', r"a\.json: non-finite number NaN"),
    ("a.json", '{"x": 1,\n}', r"a\.json, line 2: invalid JSON"),
])
def test_read_mapping_errors_name_the_file(tmp_path, name, text, match):
    with pytest.raises(InputError, match=match):
        read_mapping(_write(tmp_path, name, text), noun="limits file")


def test_the_patients_limits_read_from_toml_equal_those_from_json(tmp_path):
    values = {"angle_min_deg": -12.0, "angle_max_deg": 20.0, "torque_max_nm": 15.0, "link_timeout_s": 0.2}
    js = _write(tmp_path, "patient.json", json.dumps({"schema": "dammrl.safety/1", **values}))
    toml = _write(tmp_path, "patient.toml", 'schema = "dammrl.safety/1"\n' + "".join(f"{k} = {v}\n"
                                                                                     for k, v in values.items()))
    assert SafetyLimits.load(toml) == SafetyLimits.load(js)
    assert SafetyLimits.load(toml).angle_max_deg == 20.0 and SafetyLimits.load(toml).torque_min_nm == -20.0
    bad = _write(tmp_path, "bad.toml", "angle_max = 20.0\n")
    with pytest.raises(InputError, match="unknown safety limit") as err:
        SafetyLimits.load(bad)
    assert err.value.column == "angle_max" and str(bad) in str(err.value)


def test_the_robots_limits_read_from_json_equal_those_from_toml(tmp_path):
    toml = _write(tmp_path, "robot.toml", 'schema = "dammrl.robot_limits/1"\nangle_max_deg = 15\n'
                                          'speed_limit_deg_s = 80.0\n')
    js = _write(tmp_path, "robot.json", json.dumps({"schema": "dammrl.robot_limits/1", "angle_max_deg": 15,
                                                    "speed_limit_deg_s": 80.0}))
    assert RobotLimits.load(js, PedalParams()) == RobotLimits.load(toml, PedalParams())
    assert RobotLimits.load(js, PedalParams()).speed_limit_deg_s == 80.0
    bad = _write(tmp_path, "bad.json", json.dumps({"torque_max_nm": 50}))
    with pytest.raises(InputError) as err:
        RobotLimits.load(bad, PedalParams())
    assert err.value.column == "torque_max_nm" and str(bad) in str(err.value)


def _option(command, flag):
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    return next(a for a in parser._actions if flag in a.option_strings)


def test_limits_and_key_file_are_the_same_option_on_every_command():
    for command in (deploy, robot_sim):
        action = _option(command, "--limits")
        assert action.metavar == "LIMITS.toml|.json" and "TOML or JSON, by the suffix" in action.help
    for command in (deploy, robot_sim, robot_check):
        assert "DAMMRL_ROBOT_KEY" in _option(command, "--key-file").help


# -- --workers: exactly N (at most one per job), no silent cap -------------------------------------
def test_sweep_starts_as_many_workers_as_asked(monkeypatch):
    seen = {}

    def fake_run_jobs(jobs, function, **kw):
        seen.update(kw)
        return [({"setting": t.setting, "subject": t.subject, "seed": t.seed}, 0.0) for t in jobs]

    monkeypatch.setattr(sweep, "run_jobs", fake_run_jobs)
    tasks = sweep.make_tasks([1, 2, 3, 4], {"default": None}, [0], eval_episodes=1)
    sweep.run_sweep(tasks, task_function="workbench.sweep:fixed_policy_evaluation", max_workers=4)
    assert seen["workers"] == 4
    with pytest.raises(InputError, match="must be an integer >= 1"):
        sweep.run_sweep(tasks, task_function="workbench.sweep:fixed_policy_evaluation", max_workers=0)


class _Seen(Exception):
    pass


def test_the_pipeline_trains_on_as_many_workers_as_asked(tmp_path, monkeypatch):
    def fake_run_jobs(jobs, **kw):
        raise _Seen(kw["workers"], len(jobs))

    monkeypatch.setattr(pipeline, "run_jobs", fake_run_jobs)
    ws = SubjectWorkspace(tmp_path, "s1", create=True)
    model = ModelFile.read(SubjectModel().save(tmp_path / "model.json"))
    specs = [pipeline.TrainSpec(f"s{i}", i) for i in (1, 2, 3, 4)]
    lines = []
    for asked, started in ((3, 3), (8, 4)):                 # one worker per run at most
        with pytest.raises(_Seen) as seen:
            pipeline.train_step(ws, specs, model, pipeline.TrainBudget(64, 0, 1), workers=asked,
                                progress=lines.append)
        assert seen.value.args == (started, 4)
        assert lines[-1].endswith(f"{started} worker(s)")


def test_workers_help_says_where_the_cap_is():
    for command in (sweep_command,):
        assert "at most one per job" in _option(command, "--workers").help


# -- sweep --progress --------------------------------------------------------------------------------
def progress_task(task, *, progress=False):
    """A sweep task function that reports whether it was asked for progress bars."""
    return {"value": float(progress)}


def plain_task(task):
    return {"value": -1.0}


def test_sweep_progress_reaches_the_task_functions_that_take_it(monkeypatch):
    task = sweep.make_tasks([2], {"default": None}, [0], eval_episodes=1)[0]
    assert sweep._run_one("test_lab_conventions:progress_task", True, task)[0]["value"] == 1.0
    assert sweep._run_one("test_lab_conventions:progress_task", False, task)[0]["value"] == 0.0
    assert sweep._run_one("test_lab_conventions:plain_task", True, task)[0]["value"] == -1.0
    seen = {}

    def fake_run_sweep(tasks, **kw):
        seen.update(kw)
        raise _Seen()

    monkeypatch.setattr(sweep, "run_sweep", fake_run_sweep)
    parser = argparse.ArgumentParser()
    sweep_command.add_arguments(parser)
    for flag, want in (("--progress", True), ("--no-progress", False)):
        with pytest.raises(_Seen):
            sweep_command.run(parser.parse_args(["--settings", "2", "--task", "fixed-policy", flag]))
        assert seen["progress_bars"] is want

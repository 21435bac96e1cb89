"""What the command line and the packages import at start-up (``docs/architecture.md``, "Import time").

The time itself is measured by ``benchmarks/bench_startup.py``; these tests check the cause of a
slow start, deterministically: which heavy libraries are in ``sys.modules`` after a package import,
after ``workbench --help`` and every ``workbench COMMAND --help``, and before deploy's session starts.
Each check runs in a fresh interpreter (a module imported by an earlier test would hide one).
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from workbench.cli import _command_modules

#: Never imported by a package import or by a ``--help``: each costs a tenth of a second or more.
HEAVY = ("numpy", "scipy", "casadi", "control", "torch", "numba", "matplotlib", "ray", "onnx", "onnxruntime",
         "tqdm", "stable_baselines3", "filterpy", "pylsl", "gymnasium", "pettingzoo", "sklearn", "pandas")

#: Not imported by ``workbench deploy`` before its first sample (the runtime needs numpy, scipy.linalg,
#: CasADi's declared models and numba's compiled decision period, nothing of these).
NOT_IN_DEPLOY = ("torch", "control", "matplotlib", "scipy.signal", "scipy.stats", "scipy.optimize", "filterpy",
                 "ray", "onnx", "onnxruntime", "stable_baselines3", "gymnasium", "pettingzoo", "pylsl")

PROBE = """
import json, sys
names = json.loads(sys.argv[1])
def loaded():
    return sorted(n for n in names if n in sys.modules)
"""


def _run(code: str, names) -> object:
    out = subprocess.run([sys.executable, "-c", PROBE + code, json.dumps(list(names))], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("package", ["submodels", "rl", "identification", "workbench", "workbench.cli",
                                     "workbench.robot", "workbench.hmi"])
def test_package_import_loads_no_heavy_library(package):
    assert _run(f"import {package}\nprint(json.dumps(loaded()))", HEAVY) == []


def test_every_help_loads_no_heavy_library():
    """``workbench --help`` and each ``COMMAND --help`` in turn, as ``main`` builds them; names the first to load one."""
    commands = [name for name, _ in _command_modules()]
    assert "deploy" in commands and "train" in commands
    code = """
from workbench.cli import main
found = {}
for argv in [["--help"]] + [[c, "--help"] for c in json.loads(sys.argv[2])]:
    try:
        main(argv)
    except SystemExit:
        pass
    new = [n for n in loaded() if n not in sum(found.values(), [])]
    if new:
        found[" ".join(argv)] = new
print(json.dumps(found))
"""
    out = subprocess.run([sys.executable, "-c", PROBE + code, json.dumps(HEAVY), json.dumps(commands)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    assert json.loads(out.stdout.strip().splitlines()[-1]) == {}


def test_the_probe_sees_a_heavy_import():
    """The check above can fail: a command module that imports numpy at its top is caught."""
    assert _run("import numpy\nprint(json.dumps(loaded()))", HEAVY) == ["numpy"]


def test_deploy_imports_nothing_it_does_not_use_before_the_session(tmp_path):
    """The runtime as ``workbench deploy`` builds it (actors, subject, estimator, warm-up), short of connecting."""
    code = f"""
sys.path.insert(0, {str(Path(__file__).resolve().parent)!r})
from robot_helpers import coach_actors_file
from workbench.robot.runtime import DeployConfig, DeployRuntime, load_actors
actors, path = load_actors(coach_actors_file({str(tmp_path / "actors.json")!r}, setting=3))
rt = DeployRuntime(actors, DeployConfig("tcp://127.0.0.1:9", 1.0, {str(tmp_path / "s.csv")!r}), actors_path=str(path))
rt._warm_up()
print(json.dumps(loaded()))
"""
    assert _run(code, NOT_IN_DEPLOY) == []

"""The core install (no ``[train]`` extra): identify, design, filter, robot-sim, deploy and report
without torch, and the package exports without torch at import time.

Each command runs in a child interpreter in which torch cannot be imported (a meta-path finder
refuses it, as if it were not installed; ``sys.modules['torch'] = None`` would upset scipy's
array-API probe). The child also counts every attempt to import torch and fails if there was
one, so a command that catches the ImportError and carries on still fails the test. The CI step
``scripts/ci_packaging.sh`` does the same from a built wheel in a fresh environment.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from rl.simulator import EnvConfig
from rl.ppo_config import PPOConfig
from rl.numpy_policy import ActorsFile

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"

_PRELUDE = textwrap.dedent("""
    import atexit, os, sys

    _attempts = []

    class _NoTorch:  # as if torch were not installed
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] == "torch":
                _attempts.append(name)
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)

    sys.meta_path.insert(0, _NoTorch())

    @atexit.register
    def _report():
        if _attempts or "torch" in sys.modules:
            sys.stderr.write(f"TORCH IMPORTED: {_attempts}\\n")
            sys.stderr.flush()
            os._exit(97)
""")

_WORKBENCH = _PRELUDE + textwrap.dedent("""
    from workbench.cli import main
    sys.exit(main(sys.argv[1:]))
""")


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")


def without_torch(*args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    """``workbench ARGS`` in a child interpreter that cannot import torch."""
    return subprocess.run([sys.executable, "-c", _WORKBENCH, *args], cwd=cwd, env=_env(), capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A tiny trained run (torch, in this process), its actors exported by training as ``actors.json``."""
    from rl.training import TrainOptions, train

    out = tmp_path_factory.mktemp("core") / "run"
    config = PPOConfig(total_steps=2 * 30, num_envs=2, num_steps=30, num_minibatches=2, update_epochs=1,
                       hidden_units=8)
    train(4, out, config=config, env_config=EnvConfig(episode_s=3.0),
          options=TrainOptions(progress=False, log=lambda _s: None))
    return out


def test_the_prelude_catches_a_torch_import(tmp_path):
    r = subprocess.run([sys.executable, "-c", _PRELUDE + "\ntry:\n    import torch\nexcept ImportError:\n    pass\n"],
                       cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=60)
    assert r.returncode == 97 and "TORCH IMPORTED: ['torch']" in r.stderr


def test_identify_design_filter_without_torch(tmp_path):
    rec = str(DATA / "subject01.csv.gz")
    r = without_torch("identify", rec, "--out", "m.json", "--no-plot", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = without_torch("design", "--model", "m.json", "--out", "c.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = without_torch("filter", rec, "--model", "m.json", "--out", "e.csv", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "c.json").is_file() and (tmp_path / "e.csv").stat().st_size > 0


def test_robot_sim_and_deploy_of_exported_actors_without_torch(trained_run, tmp_path):
    actors = trained_run / "actors.json"
    assert ActorsFile.load(actors).setting["number"] == 4
    # watchdogs of 2 s on both sides: on a loaded 2-core machine 0.25 s measures the scheduler, not the code
    sim_args = ["robot-sim", "--port", "0", "--speed", "5", "--sessions", "1", "--link-timeout", "2.0"]
    sim = subprocess.Popen([sys.executable, "-c", _WORKBENCH, *sim_args], cwd=tmp_path, env=_env(),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = sim.stdout.readline()
        url = re.search(r"tcp://127\.0\.0\.1:\d+", line)
        assert url, (line, sim.stderr.read() if sim.poll() is not None else "")
        r = without_torch("deploy", str(actors), "--robot", url.group(0), "--duration", "2", "--log", "s.csv",
                          "--watchdog", "2.0", cwd=tmp_path)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "session finished: 200 samples" in r.stdout, r.stdout + r.stderr
        assert sim.wait(timeout=60) == 0, sim.stderr.read()
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.wait()
        sim.stdout.close()
        sim.stderr.close()
    assert (tmp_path / "s.csv").is_file()


def test_report_of_a_run_without_torch(trained_run, tmp_path):
    r = without_torch("report", "--run", str(trained_run), "--out", "rep", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    html = (tmp_path / "rep" / "report.html").read_text()
    assert "training" in html.lower()


def test_train_names_the_extra_without_torch(tmp_path):
    r = without_torch("train", "--setting", "2", "--out", "run", cwd=tmp_path)
    assert r.returncode == 97      # it needed torch (and said so, below): the prelude counted the import
    assert "pip install 'dammrl-workbench[train]'" in r.stderr and "Traceback" not in r.stderr


#: The names of ``rl`` that need torch when used (``[train]``); every other export works without it.
TORCH_BACKED = {"DualAgentPPO", "train", "TrainOptions", "export_run", "export_actors", "export_onnx"}


def test_package_exports_without_torch(tmp_path):
    code = _PRELUDE + textwrap.dedent("""
        import importlib
        needs_torch = []
        for pkg in ("submodels", "submodels.estimation", "identification", "identification.design", "rl",
                    "workbench"):
            module = importlib.import_module(pkg)
            for name in module.__all__:
                try:
                    getattr(module, name)
                except ModuleNotFoundError as exc:
                    assert exc.name.split(".")[0] == "torch", (pkg, name, exc)
                    needs_torch.append(name)
        print(sorted(needs_torch))
        _attempts.clear()          # the refused imports were expected: they are the names printed
        sys.modules.pop("torch", None)
    """)
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=_env(), capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == str(sorted(TORCH_BACKED))


def test_import_of_the_packages_imports_no_torch(tmp_path):
    code = _PRELUDE + "import rl, identification, workbench, submodels\nimport workbench.cli\n"
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=_env(), capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr

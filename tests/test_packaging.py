"""Packaging: the bundled study as package data, the core install without torch, figure formats.

The full check (build the wheel, install it into a fresh venv, ``workbench demo`` from another
directory) is too slow for CI; these are the in-process parts of it.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

from identification.synthetic import SUBJECTS
from submodels.subject import SubjectModel
from workbench.cli import main
from workbench.extras import missing_extra_message
from workbench.pipeline import bundled_data_dir, bundled_recordings

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"
LIBRARY = ("workbench", "rl", "identification", "submodels")


def test_bundled_study_found_through_the_package():
    d = bundled_data_dir()
    assert (d / "README.md").is_file()
    assert d.resolve() == DATA.resolve()  # an editable install or a checkout: the repository's data/
    assert [p.name for p in bundled_recordings("subject01")] == ["subject01.csv.gz"]


def test_installed_study_found_through_importlib_resources(tmp_path, monkeypatch):
    # as in a wheel: workbench/_data/ beside the modules, a data-only (namespace) package
    import workbench

    shipped = tmp_path / "_data"
    shipped.mkdir()
    for name in ("README.md", "subject01.csv.gz", "subject01.json"):
        (shipped / name).write_bytes((DATA / name).read_bytes())
    monkeypatch.setattr(workbench, "__path__", [*workbench.__path__, str(tmp_path)])
    monkeypatch.delitem(sys.modules, "workbench._data", raising=False)
    try:
        assert bundled_data_dir() == shipped
        assert bundled_recordings("subject01") == [shipped / "subject01.csv.gz"]
    finally:
        sys.modules.pop("workbench._data", None)


def test_pyproject_ships_every_package_and_the_data():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    tree = {".".join(p.parent.relative_to(ROOT).parts) for top in LIBRARY for p in (ROOT / top).rglob("__init__.py")}
    assert tree | {"workbench._data"} == set(cfg["packages"])
    assert cfg["package-dir"] == {"workbench._data": "data"}
    shipped = cfg["package-data"]["workbench._data"]
    for f in (f for f in DATA.iterdir() if f.is_file()):
        assert any(f.match(g) for g in shipped), f"{f.name} would not be in the wheel"


def test_core_metadata_has_no_torch_and_no_exact_pins():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert not any(d.startswith(("torch", "pettingzoo", "onnx", "ray")) for d in project["dependencies"])
    extras = project["optional-dependencies"]
    assert "torch>=2.3" in extras["train"]
    assert not any("==" in d for ds in [project["dependencies"], *extras.values()] for d in ds)
    assert "torch==2.13.0" in (ROOT / "constraints.txt").read_text().split()


_WITHOUT_TORCH = textwrap.dedent("""
    import sys

    class _NoTorch:  # as if torch were not installed (sys.modules['torch'] = None upsets scipy)
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] == "torch":
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)

    sys.meta_path.insert(0, _NoTorch())
    from workbench.cli import main
    sys.exit(main(sys.argv[1:]))
""")


def _workbench_without_torch(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-c", _WITHOUT_TORCH, *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def test_core_commands_run_without_torch_and_train_names_the_extra(tmp_path):
    r = _workbench_without_torch("identify", str(DATA / "subject01.csv.gz"), "--out", "m.json", "--no-plot",
                                 "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = _workbench_without_torch("design", "--model", "m.json", "--out", "c.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = _workbench_without_torch("filter", str(DATA / "subject01.csv.gz"), "--model", "m.json", "--out", "e.csv",
                                 cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = _workbench_without_torch("train", "--setting", "2", "--out", "run", cwd=tmp_path)
    assert r.returncode == 2
    assert "pip install 'dammrl-workbench[train]'" in r.stderr and "Traceback" not in r.stderr


def test_missing_extra_message_only_for_optional_modules():
    assert "[onnx]" in missing_extra_message(ModuleNotFoundError("x", name="onnxruntime.capi"))
    assert "[ray]" in missing_extra_message(ModuleNotFoundError("x", name="ray"))
    assert missing_extra_message(ModuleNotFoundError("x", name="numpy")) is None


def test_identify_plot_follows_the_suffix(tmp_path, capsys):
    out = tmp_path / "m.json"
    assert main(["identify", str(DATA / "subject01.csv.gz"), "--out", str(out), "--plot", str(tmp_path / "fit.svg"),
                 "--dpi", "120", "--quiet"]) == 0
    text = (tmp_path / "fit.svg").read_text()
    assert "<svg" in text[:1000]
    assert main(["identify", str(DATA / "subject01.csv.gz"), "--out", str(out), "--plot",
                 str(tmp_path / "fit.jpeg"), "--quiet"]) == 2
    assert ".png, .pdf, .svg" in capsys.readouterr().err


def test_bank_plot_pdf(tmp_path):
    paths = []
    for s in SUBJECTS:
        p = tmp_path / f"{s.subject}.json"
        SubjectModel(subject=s.subject, biofeedback=s.biofeedback, plant=s.plant).save(p)
        paths.append(str(p))
    pdf = tmp_path / "bank.pdf"
    assert main(["bank", *paths, "--clusters", "3", "--out", str(tmp_path / "bank.json"), "--plot", str(pdf),
                 "--quiet"]) == 0
    assert pdf.read_bytes()[:5] == b"%PDF-"


@pytest.mark.parametrize("top", LIBRARY)
def test_no_backend_switch_in_library_code(top):
    for f in (ROOT / top).rglob("*.py"):
        assert "matplotlib.use(" not in f.read_text(), f"{f}: figures go through the object API"

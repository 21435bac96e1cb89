"""Packaging: the bundled study as package data, dependency bounds, figure formats, the built wheel.

The core commands without torch are checked in ``tests/test_core_install.py``; the built wheel in
fresh environments (core, ``[train]`` with ``workbench demo`` from another directory, the minimum
versions of ``constraints-min.txt``) by ``scripts/ci_packaging.sh``, which the slow test
:func:`test_wheel_installs` runs, so CI (``./run test``) runs it.
"""

from __future__ import annotations

import re
import sys
import tomllib
from pathlib import Path

import background_check
import pytest
from packaging.requirements import Requirement
from packaging.version import Version

from identification.synthetic import SUBJECTS
from submodels.subject import SubjectModel
from workbench.cli import main
from workbench.extras import missing_extra_message
from workbench.pipeline import bundled_data_dir, bundled_recordings
from workbench import exit_codes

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
                 str(tmp_path / "fit.jpeg"), "--quiet"]) == exit_codes.BAD_INPUT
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


def _lower_bounds() -> dict[str, Version]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [*project["dependencies"], *(d for ds in project["optional-dependencies"].values() for d in ds)]
    out = {}
    for r in map(Requirement, reqs):
        if r.name == "dammrl-workbench":
            continue
        lows = [Version(s.version) for s in r.specifier if s.operator == ">="]
        assert len(lows) == 1, f"{r}: every dependency has one lower bound"
        out[r.name.lower()] = lows[0]
    return out


def test_constraints_min_pins_every_lower_bound():
    pins = {}
    for line in (ROOT / "constraints-min.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, version = re.fullmatch(r"([A-Za-z0-9_.-]+)==([0-9.]+)", line).groups()
            pins[name.lower()] = Version(version)
    bounds = _lower_bounds()
    # torch: only the CPU build 2.13.0 is on this machine's disk (constraints.txt), not the bound's 2.3
    assert bounds.pop("torch") == Version("2.3") and "torch" not in pins
    assert pins == bounds


@pytest.mark.slow
def test_wheel_installs():
    """The built wheel in fresh venvs: [train] and the demo, the core without torch, the minimum versions.

    The script runs in the background from the end of collection (``tests/background_check.py``); this
    test, the session's last, waits for it.
    """
    check = background_check.take()
    try:
        r = check.result(timeout_s=1800)
    finally:
        check.cleanup()
    steps = re.findall(r"^ci-packaging: (.*) ok in (\d+) s$", r.stderr, flags=re.M)
    print("\n".join(f"{name}: {sec} s" for name, sec in steps))
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-8000:]
    assert len(steps) == 6 and steps[-1][0] == "all"

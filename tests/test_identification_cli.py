"""``workbench identify`` and ``workbench bank``: outputs, progress, clean errors and no partial files."""

from __future__ import annotations

import gzip
import json
import re
from pathlib import Path

import pytest

from identification.bank import load_model_bank
from identification.synthetic import SUBJECTS
from submodels.subject import SubjectModel
from workbench.cli import main
from workbench import exit_codes

DATA = Path(__file__).resolve().parents[1] / "data"


def test_identify_writes_model_and_plot(tmp_path, capsys):
    out = tmp_path / "models" / "s01.json"
    rc = main(["identify", str(DATA / "subject01.csv.gz"), "--subject", "S1", "--out", str(out)])
    assert rc == 0
    err = capsys.readouterr().err
    assert "biofeedback fopdt" in err and "chosen structure: fopdt" in err and "plant:" in err
    model = SubjectModel.load(out)
    assert model.subject == "S1" and model.biofeedback.structure == "fopdt"
    assert model.biofeedback.gain_n == pytest.approx(20.0, rel=0.05)
    assert out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in out.parent.iterdir()) == ["s01.json", "s01.png"]


def _torque_x(lines):
    cells = lines[9].split(",")
    cells[lines[0].split(",").index("motor_torque_nm")] = "x"
    return lines[:9] + [",".join(cells)] + lines[10:]


@pytest.mark.parametrize("corrupt, message", [
    (_torque_x, r"bad\.csv, line 10, column 'motor_torque_nm': not a number: 'x'"),
    (lambda lines: lines[:200], r"bad\.csv, column 'vr_indicator': no biofeedback segment found"),
])
def test_identify_bad_input_exits_nonzero_without_output(tmp_path, capsys, corrupt, message):
    lines = gzip.decompress((DATA / "subject01.csv.gz").read_bytes()).decode().splitlines()
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(corrupt(lines)) + "\n")
    out = tmp_path / "out" / "model.json"
    out.parent.mkdir()
    rc = main(["identify", str(bad), "--subject", "x", "--out", str(out)])
    assert rc == exit_codes.BAD_INPUT
    err = capsys.readouterr().err
    assert "workbench identify: error:" in err
    assert re.search(message, err), err
    assert list(out.parent.iterdir()) == []  # no model, no plot, no temporary file


def test_identify_short_segment_message(tmp_path, capsys):
    lines = gzip.decompress((DATA / "subject01.csv.gz").read_bytes()).decode().splitlines()
    short = tmp_path / "short.csv"
    short.write_text("\n".join(lines[:900]) + "\n")  # 9 s of indicator following, no plant part
    out = tmp_path / "m.json"
    assert main(["identify", str(short), "--subject", "x", "--out", str(out)]) == exit_codes.BAD_INPUT
    assert "too short to fit" in capsys.readouterr().err
    assert not out.exists() and not out.with_suffix(".png").exists()


def _truth_models(tmp_path: Path) -> list[Path]:
    paths = []
    for s in SUBJECTS:
        p = tmp_path / f"{s.subject}.json"
        SubjectModel(subject=s.subject, biofeedback=s.biofeedback, plant=s.plant).save(p)
        paths.append(p)
    return paths


def test_bank_command(tmp_path, capsys):
    paths = _truth_models(tmp_path)
    out = tmp_path / "bank.json"
    assert main(["bank", *map(str, paths), "--clusters", "3", "--out", str(out), "--plot",
                 str(tmp_path / "bank.png")]) == 0
    models, weights = load_model_bank(out)
    assert len(models) == 3 and weights.sum() == pytest.approx(1.0)
    data = json.loads(out.read_text())
    assert data["schema"] == "dammrl.model-bank/1"
    members = sorted(m for e in data["entries"] for m in e["members"])
    assert members == sorted(s.subject for s in SUBJECTS)
    assert (tmp_path / "bank.png").exists()
    # seeded: the same command gives the same bank
    out2 = tmp_path / "bank2.json"
    assert main(["bank", *map(str, paths), "--clusters", "3", "--out", str(out2)]) == 0
    assert json.loads(out2.read_text())["entries"] == data["entries"]


def test_bank_command_errors(tmp_path, capsys):
    paths = _truth_models(tmp_path)[:2]
    out = tmp_path / "bank.json"
    assert main(["bank", *map(str, paths), "--clusters", "3", "--out", str(out)]) == exit_codes.BAD_INPUT
    assert "2 model(s) cannot form 3 clusters" in capsys.readouterr().err
    assert not out.exists()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"schema": "nope"}))
    assert main(["bank", str(bad), "--clusters", "1", "--out", str(out)]) == exit_codes.BAD_INPUT
    assert "bad.json, column 'schema'" in capsys.readouterr().err
    assert not out.exists()

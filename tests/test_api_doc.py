"""``docs/api.md`` runs: its ```python blocks, in order, in one namespace, in a temporary directory.

The walk takes subject 1 through Steps 0-3 with budgets of seconds; the blocks' own ``assert``
lines check that in-memory arrays identify to the file's model. Here the results are checked
against what each step must give: the files on disk, the shapes, a finished run.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from rl.runs import TrainingRun
from submodels.settings import load_controller_bank
from submodels.subject import SubjectModel

DOC = Path(__file__).resolve().parents[1] / "docs" / "api.md"


def python_blocks(text: str) -> list[str]:
    """The fenced ```python blocks of a Markdown text, in order."""
    return re.findall(r"^```python\n(.*?)^```$", text, flags=re.S | re.M)


def test_block_extraction_on_a_hand_made_text():
    text = "# t\n```python\nx = 1\n```\n\n```bash\nls\n```\ntext\n```python\ny = x + 1\n```\n"
    assert python_blocks(text) == ["x = 1\n", "y = x + 1\n"]


def test_api_walk_runs(tmp_path, monkeypatch, capsys):
    text = DOC.read_text(encoding="utf-8")
    blocks = python_blocks(text)
    assert len(blocks) >= 8
    for step in range(4):
        assert f"## Step {step}" in text
    monkeypatch.chdir(tmp_path)
    ns: dict = {"__name__": "api_doc"}
    for i, block in enumerate(blocks):
        exec(compile(block, f"{DOC.name}[block {i}]", "exec"), ns)
    out = capsys.readouterr().out
    outcome = [line.split(":")[0] for line in out.splitlines() if "re-identified:" in line]
    assert outcome in (["re-identified"], ["not re-identified"])
    # Step 0: the model file, the designed bank, the estimates
    model = SubjectModel.load(tmp_path / "subject01.json")
    assert model.subject == "subject01" and model.biofeedback == ns["model"].biofeedback
    assert len(load_controller_bank(tmp_path / "controllers.json").machine_pid) == 2
    assert ns["trace"].x_post.shape == (ns["rec"].n_samples, 3)
    assert np.max(np.abs(ns["angle_deg"] - ns["rec"].columns["pedal_angle_deg"])) < 1.0
    # Step 1: a finished run with its actors, evaluated on 4 episodes; the environments stepped
    run = TrainingRun.load(tmp_path / "run")
    assert run.status == "complete" and run.updates == 1 and (tmp_path / "run" / "actors.json").is_file()
    assert ns["ev"].episodes == 4 and (tmp_path / "curve.png").stat().st_size > 0
    assert ns["obs"].shape == (8, 11) and ns["venv"].observation_space.contains(ns["obs"])
    # Steps 2-3: the session log, its check, the report
    assert (tmp_path / "session.csv").is_file() and len(ns["check"].items) >= 4
    assert (tmp_path / "report" / "report.html").is_file()

"""``workbench demo`` end to end on the bundled subject-1 data, with a small training budget.

The demo's workspace is shared with ``tests/test_redesign.py`` (its trained designed-bank run is
the "previous policy" of the redesign test), so the expensive part runs once per session.
"""

from __future__ import annotations

import csv
import json
import re
import tempfile
from pathlib import Path
from unittest import mock

import pytest

from test_report import decode_report_images  # noqa: E402  (tests dir on sys.path)
from submodels.subject import SubjectModel
from workbench.cli import main
from workbench.workspace import SubjectWorkspace
from workbench import exit_codes

#: The test demo trains paper setting 4 only (the default demo: all eight and the designed bank,
#: 48000 decisions each), for 16 PPO updates of 32 x 300 decisions: the budget of ``workbench
#: reproduce --quick``, enough for a policy that does the exercise on subject 1, which
#: ``tests/test_redesign.py`` needs as its previous policy.
DEMO_ARGS = ["--settings", "4", "--no-bank", "--steps", "153600", "--episodes", "2"]
_CACHE: dict[str, object] = {}


def run_demo_once(capsys=None) -> dict[str, object]:
    """Run the demo once per test session into a temporary root; returns root, report path, output.

    ``decoded``: where each subject model the demo decoded came from (the ``where`` of every
    :meth:`SubjectModel.from_dict` call in this process).
    """
    if "root" not in _CACHE:
        root = Path(tempfile.mkdtemp(prefix="demo-test-"))
        import contextlib
        import io

        decoded: list[str] = []
        from_dict = SubjectModel.from_dict.__func__

        def counting(cls, data, *, where=None):
            decoded.append(str(where))
            return from_dict(cls, data, where=where)

        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), \
                mock.patch.object(SubjectModel, "from_dict", classmethod(counting)):
            code = main(["demo", "--out", str(root), *DEMO_ARGS])
        _CACHE.update(root=root, code=code, stdout=out.getvalue(), stderr=err.getvalue(), decoded=decoded)
    return _CACHE


@pytest.mark.slow
def test_demo_runs_end_to_end_and_writes_a_complete_report():
    demo = run_demo_once()
    assert demo["code"] == 0, demo["stderr"]
    report_html = Path(demo["stdout"].strip().splitlines()[-1])         # ends with the report's path
    assert report_html.name == "report.html" and report_html.is_file()
    for step in ("[1/6] import", "[2/6] identify", "[3/6] design", "[4/6] train", "[6/6] render"):
        assert step in demo["stderr"]                                   # progress
    html = report_html.read_text(encoding="utf-8")
    for sid in ("identification", "bank", "training", "tables", "comparison", "provenance"):
        assert f'<section id="{sid}">' in html, sid
    # self-contained: no external resource of any kind, every image an embedded, decodable PNG
    assert not re.search(r'(src|href)="(?!data:|#)', html)
    assert "<script" not in html and "@import" not in html and "url(" not in html
    images = decode_report_images(html)
    assert len(images) >= 4        # fits, bank trade-off, training curves, comparison plot
    for fig_id in ("identification-fits", "bank-tradeoff", "training-1", "comparison-1"):
        assert f'id="figure-{fig_id}"' in html
    rdir = report_html.parent
    t2 = {r["setting"]: r for r in csv.DictReader((rdir / "table2.csv").open())}
    assert float(t2["4"]["paper_value"]) == 2738.69 and t2["4"]["reward"] == "r_m + r_c + 5 r_e"
    assert t2["4"]["machine_pid_1"] == "12, 1.2, 12" and t2["4"]["human_pd_2"] == "2.5, 0.05"
    t3 = {r["setting"]: r for r in csv.DictReader((rdir / "table3.csv").open())}
    assert float(t3["4"]["paper_tracking_mse"]) == 4.57 and float(t3["4"]["paper_human_action_mse"]) == 468.17
    assert float(t3["4"]["tracking_mse_deg2"]) >= 0 and float(t3["4"]["human_action_mse_n2"]) > 0
    params = list(csv.DictReader((rdir / "identified-parameters.csv").open()))
    gain = next(r for r in params if r["parameter"] == "gain_n")
    assert abs(float(gain["value"]) - 20.0) < 2.0 and float(gain["std"]) > 0      # subject 1's truth: 20 N
    # the report is rendered from result objects that are all in the workspace, with provenance
    ws = SubjectWorkspace(demo["root"], "subject01", create=False)
    assert ws.verify() == []
    kinds = {a.kind for a in ws.artifacts()}
    assert kinds == {"recordings", "models", "controllers", "runs", "reports"}
    report_art = ws.artifact(rdir)
    assert {i["path"].split("/")[0] for i in report_art.inputs} == {"models", "controllers", "runs"}
    assert all(len(i["sha256"]) == 64 for i in report_art.inputs)
    data = json.loads((rdir / "report.json").read_text())
    assert [s["id"] for s in data["sections"]][:2] == ["identification", "bank"]
    # the identified model file is decoded once for the whole command (design, training, trace, report)
    model_file = str(ws.latest("models", "model", ".json"))
    assert demo["decoded"].count(model_file) == 1, demo["decoded"]


@pytest.mark.slow
def test_second_demo_adds_versions_beside_the_first():
    demo = run_demo_once()
    assert demo["code"] == 0, demo["stderr"]
    root = demo["root"]
    ws = SubjectWorkspace(root, "subject01", create=False)
    first_report = ws.latest("reports", "report")
    code = main(["report", "--workspace", str(root), "--subject", "subject01"])
    assert code == 0
    second = ws.latest("reports", "report")
    assert second != first_report and first_report.is_dir() and second.name == "report-v002"
    assert len(ws.artifacts("recordings")) == 2        # the recording and its sidecar, imported once


def test_demo_bad_arguments_are_clean_errors(capsys, tmp_path):
    assert main(["demo", "--out", str(tmp_path), "--subject", "nobody"]) == exit_codes.BAD_INPUT
    assert "no bundled recording for 'nobody'" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path), "--settings", "2-x"]) == exit_codes.BAD_INPUT
    assert not (tmp_path / "subjects").exists()

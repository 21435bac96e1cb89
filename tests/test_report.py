"""Report renderer: self-contained HTML (decodable embedded PNGs), Markdown, CSV, built from result dicts."""

from __future__ import annotations

import base64
import csv
import io
import json
import re

import numpy as np
import pytest

from workbench.report import Figure, Report, Section, Table
from rl.tables import paper_table3, relation_sentences
from submodels.settings import load_settings
from workbench.report_sections import comparison_section, spec_section, tables_section, training_section
from workbench.report_traces import SessionTrace

PAPER_TABLE3 = paper_table3(load_settings())


def decode_report_images(html_text: str) -> list[np.ndarray]:
    """Every <img> of a report: must be a base64 PNG data URI that decodes to a non-empty image."""
    import matplotlib.image as mpimg

    srcs = re.findall(r'<img[^>]*src="([^"]+)"', html_text)
    images = []
    for src in srcs:
        assert src.startswith("data:image/png;base64,"), src[:40]
        png = base64.b64decode(src.split(",", 1)[1], validate=True)
        img = mpimg.imread(io.BytesIO(png), format="png")
        assert img.ndim == 3 and img.shape[0] > 50 and img.shape[1] > 50
        images.append(img)
    return images


def _trace(setting: str, completed: bool = True) -> SessionTrace:
    t = np.arange(0, 30, 0.1)
    ref = 15 * np.sin(2 * np.pi * 0.2 * t)
    return SessionTrace(subject="s1", setting=setting, source="simulation", time_s=t, reference_deg=ref,
                        angle_deg=ref - 1.0, human_action_n=np.full(t.size, 3.0),
                        indicator=np.where(t < 15, 1.0, 0.0), machine_pid_index=np.where(t < 10, 0.0, 1.0),
                        completed=completed)


def test_trace_statistics_and_json_round_trip():
    tr = _trace("2")
    assert tr.tracking_mse_deg2 == pytest.approx(1.0) and tr.human_action_mse_n2 == pytest.approx(9.0)
    back = SessionTrace.from_dict(json.loads(json.dumps(tr.to_dict())))
    assert np.array_equal(back.angle_deg, tr.angle_deg) and back.setting == "2"


def test_report_writes_self_contained_html_markdown_csv(tmp_path):
    metrics = [{"global_step": 100 * (i + 1), "charts/episodic_return": -100.0 + 10 * i,
                "charts/rollout_reward_mean": -1.0 + 0.1 * i,
                **{f"losses/{a}/{k}": float(i) for a in ("human", "machine")
                   for k in ("pg_loss", "v_loss", "entropy", "explained_variance")}} for i in range(4)]
    settings = {2: {"reward": {"tracking": 1, "comfort": 1, "effort": 5}, "human_pd": [[30, 0.2], [15, 0.1]],
                    "machine_pid": [[12, 1.2, 12], [6, 0.6, 6]], "paper_value": 1940.5},
                6: {"reward": {"tracking": 1, "comfort": 8, "effort": 1}, "human_pd": [[30, 0.2], [15, 0.1]],
                    "machine_pid": [[12, 1.2, 12], [6, 0.6, 6]], "paper_value": 908.92}}
    rows = [{"setting": 2, "value": -50.0, "human_action_mse_n2": 40.0, "tracking_mse_deg2": 3.0},
            {"setting": 2, "value": -70.0, "human_action_mse_n2": 60.0, "tracking_mse_deg2": 5.0},
            {"setting": 6, "value": -20.0, "human_action_mse_n2": 10.0, "tracking_mse_deg2": 1.0}]
    report = Report("Test report", (
        training_section({"setting 2": metrics}),
        tables_section(rows, settings, subject="s1"),
        comparison_section([_trace("2"), _trace("6", completed=False)]),
    ))
    paths = report.write(tmp_path)
    html_text = paths["html"].read_text()
    for sid in ("training", "tables", "comparison"):
        assert f'<section id="{sid}">' in html_text
    assert "http://" not in html_text and "https://" not in html_text and "<script" not in html_text
    assert len(decode_report_images(html_text)) == 3
    md = paths["markdown"].read_text()
    assert "## Tables 2 and 3" in md and "images/comparison-2.png" in md
    assert (tmp_path / "images" / "comparison-2.png").read_bytes().startswith(b"\x89PNG")
    t3 = list(csv.DictReader(paths["csv:table3"].open()))
    assert [r["setting"] for r in t3] == ["2", "6"]
    assert float(t3[0]["human_action_mse_n2"]) == pytest.approx(50.0)      # mean over the two seeds
    assert float(t3[0]["paper_tracking_mse"]) == PAPER_TABLE3[2][1]
    t2 = list(csv.DictReader(paths["csv:table2"].open()))
    assert t2[0]["reward"] == "r_m + r_c + 5 r_e" and float(t2[1]["paper_value"]) == 908.92
    data = json.loads(paths["json"].read_text())
    assert [s["id"] for s in data["sections"]] == ["training", "tables", "comparison"]


def test_relations_are_stated_whichever_way_they_come_out():
    stats = {2: {"value": -10.0, "tracking_mse_deg2": 5.0, "human_action_mse_n2": 50.0},
             4: {"value": -5.0, "tracking_mse_deg2": 1.0, "human_action_mse_n2": 40.0},
             6: {"value": -1.0, "tracking_mse_deg2": 9.0, "human_action_mse_n2": 60.0},
             8: {"value": -2.0, "tracking_mse_deg2": 2.0, "human_action_mse_n2": 10.0}}
    text = " ".join(relation_sentences(stats, load_settings()))
    assert "45 vs 35 N^2 — holds" in text
    assert "setting 4 (-5 vs -10); it tracks better" in text
    assert "higher value is setting 6" in text and "order of the values differs" in text


def test_spec_section_and_bad_ids():
    check = {"items": [{"name": "tracking_mse_deg2", "value": 30.0, "limit": "<= 25", "passed": False}],
             "passed": False, "spec": {"name": "default"}}
    ok = {"items": [{"name": "tracking_mse_deg2", "value": 3.0, "limit": "<= 25", "passed": True}],
          "passed": True, "spec": {"name": "default"}}
    sec = spec_section({"before": check, "after": ok})
    assert sec.tables[0].rows[0] == ("tracking_mse_deg2", "<= 25", 30.0, False, 3.0, True)
    with pytest.raises(ValueError, match="duplicate section ids"):
        Report("x", (Section("a", "A"), Section("a", "B")))
    with pytest.raises(ValueError, match="not PNG"):
        Figure("f", "F", b"GIF89a")
    with pytest.raises(ValueError, match="row 0 has 1 cells"):
        Table("t", "T", ("a", "b"), ((1,),))

"""Report renderer: self-contained HTML (decodable embedded PNGs), Markdown, CSV, built from result dicts."""

from __future__ import annotations

import base64
import csv
import html
import io
import json
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from test_hmi_browser import driver  # noqa: F401  (tests dir on sys.path; the headless Chromium fixture)
from workbench.report import Figure, Report, Section, Table, column_label
from rl.tables import paper_table3, relation_sentences
from submodels.settings import load_settings
from workbench.report_sections import (
    bank_section,
    comparison_section,
    identification_section,
    spec_section,
    tables_section,
    training_section,
)
from workbench.report_traces import SessionTrace

PAPER_TABLE3 = paper_table3(load_settings())
SVG = "{http://www.w3.org/2000/svg}"


def decode_report_images(html_text: str) -> list[object]:
    """Every <img> of a report: a base64 PNG or SVG data URI that decodes to a non-empty image.

    PNGs come back as arrays, SVGs as their parsed root element (a vector figure with drawn paths).
    """
    import matplotlib.image as mpimg

    srcs = re.findall(r'<img[^>]*src="([^"]+)"', html_text)
    images = []
    for src in srcs:
        kind, data = src.split(",", 1)
        raw = base64.b64decode(data, validate=True)
        if kind == "data:image/svg+xml;base64":
            root = ET.fromstring(raw)
            assert root.tag == SVG + "svg"
            width, height = (float(re.match(r"[\d.]+", root.get(k)).group()) for k in ("width", "height"))
            assert width > 50 and height > 50 and len(root.findall(f".//{SVG}path")) > 10
            images.append(root)
            continue
        assert kind == "data:image/png;base64", src[:40]
        img = mpimg.imread(io.BytesIO(raw), format="png")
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


# ---------------------------------------------------------------------------------------------
# Readable reports: headers in words with units, tables that fit, vector figures
# ---------------------------------------------------------------------------------------------
def _wide_bank() -> dict:
    """A controller bank (``dammrl.controller-bank/1`` shape) whose cells take the widest formats."""
    metrics = {"phase_margin_deg": 47.39421, "gain_margin_db": 21.34567, "bandwidth_hz": 0.0001296,
               "sim_overshoot_percent": 33.41234, "tracking_ise_rad2_s": 1.816e-05, "tracking_rms_deg": 5.817321,
               "peak_torque_nm": 43.69871}
    machine = [{"gains": {"kp": 69.86123, "ki": 3151.234, "kd": 7.311234}, "torque_budget_nm": 43.7,
                "metrics": metrics, "constraints_met": {"phase_margin": True, "overshoot": False}}
               for _ in range(3)]
    presets = [{"settings": [1, 2, 3, 4, 5, 6, 7, 8], "gains": {"kp": 12, "ki": 1.2, "kd": 12}, "metrics": metrics}
               for _ in range(3)]
    human = [{"gains": {"kp": 30.0, "kd": 0.2}, "target_torque_nm": 1.5123, "indicator_level": 2,
              "metrics": {"static_torque_nm": 1.5123, "peak_torque_nm": 2.3456, "bandwidth_hz": 1.2345,
                          "noise_torque_std_nm": 0.012345}}]
    return {"subject": "s1", "machine_pid": machine, "presets": {"machine_pid": presets}, "human_pd": human,
            "all_constraints_met": False}


def _model() -> dict:
    return {"subject": "s1", "biofeedback": {"structure": "fopdt", "params": {"gain_n": 20.0, "delay_s": 0.19},
                                             "std": {"gain_n": 0.5, "delay_s": 0.01}, "fit_percent": 90.0},
            "plant": {"params": {"inertia_kg_m2": 0.05}, "std": {"inertia_kg_m2": 0.001}, "fit_percent": 97.0}}


@pytest.mark.parametrize("name, label", [
    ("gain_n", "Gain [N]"), ("torque_budget_nm", "Torque budget [N·m]"), ("relative_std_percent", "Relative std [%]"),
    ("tracking_ise_rad2_s", "Tracking ISE [rad²·s]"), ("human_action_mse_n2", "Human action MSE [N²]"),
    ("tracking_mse_deg2", "Tracking MSE [deg²]"), ("damping_nm_s_per_rad", "Damping [N·m·s/rad]"),
    ("natural_frequency_rad_s", "Natural frequency [rad/s]"), ("gain_margin_db", "Gain margin [dB]"),
    ("created_utc", "Created (UTC)"), ("kp", "Kp"), ("tracking_mse_deg2_mean", "Tracking MSE mean [deg²]"),
    ("constraints_met", "Constraints met"), ("sub-model", "Sub-model"), ("Already words", "Already words"),
])
def test_column_label_words_with_units(name, label):
    assert column_label(name) == label


def test_headers_in_words_while_csv_and_json_keep_field_names(tmp_path):
    report = Report("Readable", (identification_section(_model()), bank_section(_wide_bank())))
    paths = report.write(tmp_path)
    html_text = paths["html"].read_text(encoding="utf-8")
    machine = re.search(r'id="table-bank-machine".*?</table>', html_text, re.S).group()
    headers = [html.unescape(h) for h in re.findall(r"<th[^>]*>([^<]*)</th>", machine)]
    assert headers == ["Controller", "Kp", "Ki", "Kd", "Torque budget [N·m]", "Phase margin [deg]",
                       "Gain margin [dB]", "Bandwidth [Hz]", "Overshoot, simulated [%]", "Tracking ISE [rad²·s]",
                       "Tracking RMS [deg]", "Peak torque [N·m]", "Constraints met"]
    assert 'title="torque_budget_nm"' in machine                  # the field name is still there on hover
    params = re.search(r'id="table-identified-parameters".*?</table>', html_text, re.S).group()
    assert "<th scope=\"col\" title=\"relative_std_percent\">Relative std [%]</th>" in params
    assert '<td class="t">Gain [N]</td>' in params and "gain_n" not in params    # a text cell, left-aligned
    md = paths["markdown"].read_text(encoding="utf-8")
    assert "| Controller | Kp | Ki | Kd | Torque budget [N·m] |" in md and "| Gain [N] |" in md
    rows = list(csv.reader(paths["csv:bank-machine"].open(encoding="utf-8")))
    assert rows[0][:5] == ["controller", "kp", "ki", "kd", "torque_budget_nm"]
    assert float(rows[1][4]) == 43.7
    params_csv = list(csv.DictReader(paths["csv:identified-parameters"].open(encoding="utf-8")))
    assert [r["parameter"] for r in params_csv] == ["gain_n", "delay_s", "inertia_kg_m2"]
    assert float(params_csv[0]["relative_std_percent"]) == pytest.approx(2.5)       # 100 * 0.5 / 20
    data = json.loads(paths["json"].read_text())
    table = data["sections"][1]["tables"][0]
    assert table["columns"][4] == "torque_budget_nm" and table["headers"][4] == "Torque budget [N·m]"
    assert data["sections"][0]["tables"][0]["rows"][0][1] == "gain_n"


def test_tables_sit_in_a_scroll_box_and_figures_are_svg(tmp_path):
    wide = Table("wide", "Forty columns", tuple(f"quantity_{i}_nm" for i in range(40)), ((1234.5678,) * 40,))
    report = Report("Wide", (Section("wide", "Wide", tables=(wide,)),
                             comparison_section([_trace("2")]),
                             Section("png", "Picture", figures=(Figure("pic", "A picture", _png()),))))
    paths = report.write(tmp_path)
    html_text = paths["html"].read_text(encoding="utf-8")
    assert html_text.count('<div class="table-scroll"><table>') == 2 and ".table-scroll{overflow-x:auto" in html_text
    images = decode_report_images(html_text)
    assert isinstance(images[0], ET.Element) and isinstance(images[1], np.ndarray)   # line plot SVG, picture PNG
    svg = (tmp_path / "images" / "comparison-1.svg").read_bytes()
    assert (tmp_path / "images" / "comparison-1.png").read_bytes().startswith(b"\x89PNG")
    assert base64.b64encode(svg).decode() in html_text                                # the HTML embeds that SVG
    assert "images/comparison-1.png" in paths["markdown"].read_text()
    fig = json.loads(paths["json"].read_text())["sections"][1]["figures"][0]
    assert fig["file"] == "images/comparison-1.png" and fig["svg"] == "images/comparison-1.svg"
    with pytest.raises(ValueError, match="not SVG"):
        Figure("f", "F", _png(), svg=b"<html>")


def _png() -> bytes:
    from workbench.report import new_figure

    fig = new_figure((2, 1))
    fig.subplots().plot([0, 1], [0, 1])
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=60)
    return buf.getvalue()


def test_controller_bank_table_fits_a_1280_px_window_and_wide_tables_scroll_inside(tmp_path, driver):  # noqa: F811
    wide = Table("wide", "Forty columns", tuple(f"quantity_{i}_nm" for i in range(40)), ((1234.5678,) * 40,))
    report = Report("Width", (bank_section(_wide_bank()), Section("wide", "Wide", tables=(wide,))))
    page = report.write(tmp_path)["html"]
    driver.set_window_size(1280, 800)
    driver.get(page.resolve().as_uri())
    width = driver.execute_script("return window.innerWidth")
    boxes = driver.execute_script("return Object.fromEntries(Array.from(document.querySelectorAll('.table-scroll'))"
                                  ".map(e => [e.parentElement.id, [e.scrollWidth, e.clientWidth]]))")
    page_width = driver.execute_script("return document.documentElement.scrollWidth")
    print("window", width, "page", page_width, "tables [scroll, visible] px:", boxes)
    assert 1200 <= width <= 1280
    assert boxes["table-bank-machine"][0] <= boxes["table-bank-machine"][1]       # fits: no sideways scrolling
    assert boxes["table-bank-human"][0] <= boxes["table-bank-human"][1]
    assert boxes["table-wide"][0] > 2 * boxes["table-wide"][1]                  # too wide: scrolls in its box ...
    assert page_width <= width                                                    # ... and the page does not


def test_tables_section_says_why_each_policy_does_what_it_does():
    settings = {6: {"reward": {"tracking": 1, "comfort": 8, "effort": 1}, "human_pd": [[30, 0.2], [15, 0.1]],
                    "machine_pid": [[12, 1.2, 12], [6, 0.6, 6]], "paper_value": 908.92}}
    why = {"reward_tracking_sum": 10.0, "reward_comfort_sum": 2.0, "reward_effort_sum": 3.0,
           "indicator_changes_per_s": 0.5, "followed_fraction": 1.0}
    rows = [{"setting": 6, "value": -20.0, "human_action_mse_n2": 10.0, "tracking_mse_deg2": 1.0,
             "rest_fraction": 0.99, **why},
            {"setting": 6, "value": -30.0, "human_action_mse_n2": 20.0, "tracking_mse_deg2": 2.0,
             "rest_fraction": 0.97, **why}]
    sec = tables_section(rows, settings)
    (table,) = [t for t in sec.tables if t.id == "why"]
    (row,) = table.rows
    cells = dict(zip(table.columns, row))
    # weighted as in the reward: -1 * 10, -8 * 2, +1 * 3; rest 98 % of the session (the mean of the two seeds)
    assert cells["tracking_term"] == -10.0 and cells["comfort_term"] == -16.0 and cells["effort_term"] == 3.0
    assert cells["rest_percent"] == pytest.approx(98.0)
    bare = [{k: v for k, v in rows[0].items() if k != "rest_fraction"}]      # evaluations from before the metrics
    assert not [t for t in tables_section(bare, settings).tables if t.id == "why"]

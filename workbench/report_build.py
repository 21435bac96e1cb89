"""Assemble reports from result files: a subject workspace, or loose JSON results.

The one owner of report assembly: ``workbench report``, the pipeline's report step and the
workbench's other reports build their sections here. The sections come from :mod:`workbench.report_sections`; the
result files are the JSON forms of the result objects: ``MODEL.json`` (``dammrl.submodels/1``),
``CONTROLLERS.json`` (``dammrl.controller-bank/1``), run directories (``dammrl.run/1``, metrics,
``evaluation.json``, ``trace.json``), ``tables.json`` (``dammrl.tables/1`` from ``workbench
reproduce``) and ``sweep.json`` (``dammrl.sweep/1``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import re
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from rl.rollout import BEHAVIOUR_COLUMNS
from rl.evaluate import evaluation_row
from rl.runs import EVALUATION_JSON, METRICS, TRACE_JSON, TrainingRun, read_metrics
from submodels.errors import InputError
from submodels.io import read_json, require_schema
from submodels.settings import load_settings
from submodels.subject import ModelFile
from workbench.report import Figure, Report, Section, Table
from workbench.report_sections import (
    bank_section,
    comparison_section,
    fit_replays,
    identification_section,
    provenance_section,
    tables_section,
    training_section,
)
from workbench.report_traces import SessionTrace
from workbench.sweep import SweepResult
from workbench.workspace import SubjectWorkspace, package_versions, sha256_path


def tables_rows(tables: Mapping[str, Any], *, where: str = "tables.json") -> tuple[list[dict[str, Any]], list[str]]:
    """Evaluation rows and the stated relations of a ``dammrl.tables/1`` file."""
    require_schema(tables, "dammrl.tables/1", "a tables file", where)
    rows = []
    for n, r in (tables.get("settings") or {}).items():
        per_seed = r.get("per_seed") if isinstance(r, Mapping) else None
        for seed, sr in (per_seed.items() if isinstance(per_seed, Mapping) and per_seed else [(None, r)]):
            try:
                rows.append({"setting": int(n), "seed": seed, "value": sr["value"],
                             "human_action_mse_n2": sr["human_action_mse"], "tracking_mse_deg2": sr["tracking_mse_deg2"],
                             **{k: sr.get(k) for k in BEHAVIOUR_COLUMNS}})
            except (KeyError, TypeError, ValueError):
                raise InputError("each setting (and seed) needs value, human_action_mse and tracking_mse_deg2",
                                 path=where, column=f"settings.{n}" + ("" if seed is None else f".per_seed.{seed}")
                                 ) from None
    rel = []
    for r in tables.get("relations") or []:
        if isinstance(r, Mapping):
            verdict = r.get("verdict") or ("holds" if r.get("here") else "does not hold")
            rel.append(f"{verdict.capitalize()} here: {r.get('claim', '')} {r.get('detail', '')}".strip())
    return rows, rel


def sweep_sections(sweep: Mapping[str, Any], *, where: str = "sweep.json") -> list[Any]:
    """A Table 2/3 section per subject of a sweep, and a table of every row."""


    res = SweepResult.from_dict(sweep, where=where)
    paths = {t.settings_path for t in res.tasks}
    settings = {n: s.to_dict() for n, s in load_settings(next(iter(paths)) if len(paths) == 1 else None).items()}
    out = []
    subjects = sorted({r["subject"] for r in res.rows})
    for subj in subjects:
        rows = [r for r in res.rows if r["subject"] == subj]
        sec = tables_section(rows, settings, subject=subj,
                             budget_note=f"Sweep on the {res.backend} backend; {len(rows)} tasks, seeds averaged.")
        safe = re.sub(r"[^a-z0-9_-]+", "-", subj.lower()).strip("-") or "subject"
        renamed = tuple(dataclasses.replace(t, id=f"{t.id}-{safe}") for t in sec.tables)
        out.append(dataclasses.replace(sec, id=f"tables-{safe}", title=f"{sec.title} (subject {subj})",
                                       tables=renamed))
    out.append(Section("sweep", "Sweep rows", tables=(Table.from_records("sweep-rows", "Every task", res.table()),)))
    return out


def _file_sections(model: str | None, bank: str | None, runs: Sequence[str], tables: str | None,
                   sweep: str | None) -> list[Any]:

    sections: list[Any] = []
    if model:
        sections.append(identification_section(ModelFile.read(model).document, model_label=str(model)))
    if bank:
        sections.append(bank_section(read_json(bank)))
    if runs:
        sections.extend(run_sections({run_label(r): Path(r) for r in runs}))
    if tables:
        rows, rel = tables_rows(read_json(tables), where=str(tables))
        settings = {n: s.to_dict() for n, s in load_settings().items()}
        sec = tables_section(rows, settings, subject="1 (model)",
                             budget_note=f"From {tables} (workbench reproduce).")

        sections.append(dataclasses.replace(
            sec, id="tables-reproduced", title=f"{sec.title} (workbench reproduce)",
            tables=tuple(dataclasses.replace(t, id=f"{t.id}-reproduced") for t in sec.tables),
            paragraphs=tuple(rel) + sec.paragraphs))
    if sweep:
        sections.extend(sweep_sections(read_json(sweep), where=str(sweep)))
    return sections


def run_label(run_dir: str | Path) -> str:
    """The label of a run directory: ``s2`` for a workspace's ``run-s2-v003``, else the directory's name."""
    name = Path(run_dir).name
    m = re.match(r"^run-(.+)-v\d+$", name)
    return m.group(1) if m else name


def run_key(label: str, run: TrainingRun) -> Any:
    """The key of a run's rows in the Table 2/3 analogues.

    A run of one of the paper's settings as the paper gives it (no controller bank file, the
    setting equal to the packaged Table 2 entry) keys by that setting's number, so it stands beside
    the paper's row; any other run (a designed bank, a redesign, a modified setting) by its label.
    """
    number = run.setting.get("number")
    if run.bank_source is None and isinstance(number, int):
        paper = load_settings().get(number)
        if paper is not None and paper.to_dict() == run.setting:
            return number
    return label


def run_sections(runs: Mapping[str, Path], *, subject: str = "", budget_note: str = "",
                 metric_label: Callable[[str, Path], str] | None = None) -> list[Any]:
    """Training curves, Table 2/3 analogues and comparison plots of run directories.

    Parameters
    ----------
    runs : mapping label -> run directory
    subject : str
        Named in the tables' title.
    budget_note : str
        A paragraph under the tables (the training budget).
    metric_label : callable, optional
        ``metric_label(label, run_dir)``: the name of a run's training curve (default: its label).
    """

    metrics, rows, settings, traces = {}, [], {}, []
    for label, rd in runs.items():
        run = TrainingRun.load(rd)
        metrics[metric_label(label, Path(rd)) if metric_label else label] = read_metrics(Path(rd) / METRICS)
        key = run_key(label, run)
        settings[key] = run.setting
        if (Path(rd) / EVALUATION_JSON).is_file():
            rows.append({"setting": key, **evaluation_row(read_json(Path(rd) / EVALUATION_JSON))})
        if (Path(rd) / TRACE_JSON).is_file():
            traces.append(SessionTrace.from_dict(read_json(Path(rd) / TRACE_JSON), where=str(Path(rd) / TRACE_JSON)))
    out = [training_section(metrics)] if metrics else []
    if rows:
        out.append(tables_section(rows, settings, subject=subject, budget_note=budget_note))
    if traces:
        out.append(comparison_section(traces))
    return out


def build_files_report(out: Path, *, model: str | None = None, bank: str | None = None, runs: Sequence[str] = (),
                       tables: str | None = None, sweep: str | None = None, title: str | None = None
                       ) -> dict[str, Path]:
    """Render a report of loose result files into ``out`` (atomically, file by file)."""

    sections = _file_sections(model, bank, runs, tables, sweep)
    files = [p for p in [model, bank, *runs, tables, sweep] if p]
    arts = [{"path": str(p), "kind": "input", "sha256": sha256_path(p)} for p in files]
    sections.append(provenance_section(arts, versions=package_versions()))
    return Report(title or "DAMMRL workbench report", tuple(sections), meta={"inputs": arts}).write(out)


def report_step(ws: SubjectWorkspace, *, model: ModelFile | None, bank: Path | None, runs: Mapping[str, Path],
                title: str | None = None, command: str = "report", extra_sections: Sequence[Any] = (),
                budget_note: str = "") -> Path:
    """Render the report from the artifacts; commits ``reports/report-vNNN/``."""
    report = build_report(ws, model=model, bank=bank, runs=runs, title=title, extra_sections=extra_sections,
                          budget_note=budget_note)
    inputs = [p for p in [model and model.path, bank, *runs.values()] if p is not None]
    with ws.new_artifact("reports", "report", directory=True, inputs=inputs, command=command,
                         parameters={"runs": sorted(runs)}) as st:
        report.write(st.path)
    return st.final_path


def build_report(ws: SubjectWorkspace, *, model: ModelFile | None, bank: Path | None, runs: Mapping[str, Path],
                 title: str | None = None, extra_sections: Sequence[Any] = (), budget_note: str = "") -> Report:
    """The :class:`workbench.report.Report` of a subject's artifacts (nothing is written)."""

    sections = []
    if model is not None:
        png = model.path.with_suffix(".png")
        sec = identification_section(model.document, model_label=ws.relative(model.path))
        if png.is_file():
            sec = dataclasses.replace(sec, figures=(Figure("identification-fits", "Measured vs simulated",
                                                           png.read_bytes(), "the identification result's own "
                                                           "plot: every experiment, validation part shaded"),))
        else:  # replay on the recordings it was identified from (a re-identified model has a session instead)
            recs = [ws.dir / i["path"] for i in ws.artifact(model.path).inputs
                    if i["path"].startswith("recordings/") and not i["path"].endswith(".json")]
            sec = identification_section(model.document, fit_replays(model.model, recs) if recs else (),
                                         model_label=ws.relative(model.path))
        sections.append(sec)
    if bank is not None:
        sections.append(bank_section(read_json(bank)))
    sections.extend(run_sections(runs, subject=ws.subject, budget_note=budget_note,
                                 metric_label=lambda label, rd: f"{label} ({ws.relative(rd)})"))
    sections.extend(extra_sections)
    used = [p for p in [model and model.path, bank, *runs.values()] if p is not None]
    arts = [ws.artifact(p).to_dict() for p in used]
    for p in used:
        for inp in ws.artifact(p).inputs:
            if not any(a["path"] == inp["path"] for a in arts):
                with contextlib.suppress(InputError):
                    arts.insert(0, ws.artifact(ws.dir / inp["path"]).to_dict())
    sections.append(provenance_section(arts, versions=package_versions(),
                                       notes=(f"Subject workspace {ws.dir}.",)))
    return Report(title or f"DAMMRL workbench report: subject {ws.subject}", tuple(sections),
                  meta={"subject": ws.subject, "artifacts": arts})


def _newest_runs(ws: Any) -> dict[str, Path]:
    """The newest version of each run stem (``run-controllers``, ``run-s2``, ...)."""
    newest: dict[str, tuple[int, Path]] = {}
    for a in ws.artifacts("runs"):
        m = re.match(r"^run-(.+)-v(\d+)$", Path(a.path).name)
        if m and (ws.dir / a.path).is_dir():
            label, v = m.group(1), int(m.group(2))
            if label not in newest or v > newest[label][0]:
                newest[label] = (v, ws.dir / a.path)
    return {k: v for k, (_, v) in sorted(newest.items())}


def workspace_report(root: str | Path, subject: str, *, model: str | None = None, bank: str | None = None,
                     runs: Sequence[str] = (), tables: str | None = None, sweep: str | None = None,
                     title: str | None = None) -> Path:
    """Render and commit a report of a subject's artifacts; returns the report directory."""

    ws = SubjectWorkspace(root, subject, create=False)
    model_p = Path(model) if model else ws.latest("models", "model", ".json")
    model_f = None if model_p is None else ModelFile.read(model_p)
    bank_p = Path(bank) if bank else ws.latest("controllers", "controllers", ".json")
    run_map = {run_label(r): Path(r) for r in runs} if runs else _newest_runs(ws)
    if model_p is None and bank_p is None and not run_map:
        raise InputError("the subject's workspace has no model, bank or run yet", path=ws.dir)
    extra = _file_sections(None, None, (), tables, sweep)
    return report_step(ws, model=model_f, bank=bank_p, runs=run_map, title=title, command="workbench report",
                       extra_sections=extra)


__all__ = ["tables_rows", "sweep_sections", "run_label", "run_key", "run_sections", "build_report", "report_step", "build_files_report", "workspace_report"]

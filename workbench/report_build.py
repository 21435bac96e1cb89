"""Assemble reports from result files: a subject workspace, or loose JSON results.

Used by ``workbench report``. The sections come from :mod:`workbench.report_sections`; the
result files are the JSON forms of the result objects: ``MODEL.json`` (``dammrl.submodels/1``),
``BANK.json`` (``dammrl.controller-bank/1``), run directories (``dammrl.run/1``, metrics,
``evaluation.json``, ``trace.json``), ``tables.json`` (``dammrl.tables/1`` from ``workbench
reproduce``) and ``sweep.json`` (``dammrl.sweep/1``).
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

from rl.rollout import BEHAVIOUR_COLUMNS
from rl.runs import TrainingRun, read_metrics
from submodels.errors import InputError
from submodels.io import read_json, require_schema
from submodels.settings import load_settings
from workbench.pipeline import EVALUATION_JSON, TRACE_JSON, evaluation_row, report_step
from workbench.report import Report, Section, Table
from workbench.report_sections import (
    bank_section,
    comparison_section,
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
        sections.append(identification_section(read_json(model), model_label=str(model)))
    if bank:
        sections.append(bank_section(read_json(bank)))
    if runs:
        sections.extend(run_sections({Path(r).name: Path(r) for r in runs}))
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


def run_sections(runs: Mapping[str, Path], *, subject: str = "") -> list[Any]:
    """Training curves, Table 2/3 analogues and comparison plots of run directories."""

    metrics, rows, settings, traces = {}, [], {}, []
    for label, rd in runs.items():
        run = TrainingRun.load(rd)
        metrics[label] = read_metrics(Path(rd) / "metrics.jsonl")
        key: Any = run.setting.get("number") if run.bank_source is None else label
        settings[key] = run.setting
        if (Path(rd) / EVALUATION_JSON).is_file():
            rows.append({"setting": key, **evaluation_row(read_json(Path(rd) / EVALUATION_JSON))})
        if (Path(rd) / TRACE_JSON).is_file():
            traces.append(SessionTrace.from_dict(read_json(Path(rd) / TRACE_JSON), where=str(Path(rd) / TRACE_JSON)))
    out = [training_section(metrics)] if metrics else []
    if rows:
        out.append(tables_section(rows, settings, subject=subject))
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


def _newest_runs(ws: Any) -> dict[str, Path]:
    """The newest version of each run stem (``run-bank``, ``run-s2``, ...)."""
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
    bank_p = Path(bank) if bank else ws.latest("banks", "bank", ".json")
    if runs:
        run_map = {}
        for r in runs:
            m = re.match(r"^run-(.+)-v\d+$", Path(r).name)
            run_map[m.group(1) if m else Path(r).name] = Path(r)
    else:
        run_map = _newest_runs(ws)
    if model_p is None and bank_p is None and not run_map:
        raise InputError("the subject's workspace has no model, bank or run yet", path=ws.dir)
    extra = _file_sections(None, None, (), tables, sweep)
    return report_step(ws, model=model_p, bank=bank_p, runs=run_map, title=title, command="workbench report",
                       extra_sections=extra)


__all__ = ["tables_rows", "sweep_sections", "run_sections", "build_files_report", "workspace_report"]

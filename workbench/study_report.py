"""The report of ``workbench study`` (:mod:`workbench.study`): ``OUT/study.{md,html,csv,json}`` and plots.

:func:`write_study_report` takes the study record of :func:`workbench.study.run_study`, adds the
statistics over subjects (:func:`workbench.study.across_subjects`), the paper's observations
(:func:`workbench.study.observations`) and the single- vs multiple-model comparison
(:func:`workbench.study.compare_policies`), and writes

* ``study.html``: one self-contained page (the report builders of :mod:`workbench.report`);
* ``study.md``: the same text and tables, its images in ``images/`` (PNG, with the SVG beside it);
* ``study.csv``: one row per subject x setting x policy x seed;
* ``study.json``: the study record with the statistics (``dammrl.subject-study/1``).

Plots (matplotlib object API, no pyplot state): one panel per setting with every subject's
session outcome against the specification, and the reference subject's and the strongest
subject's sessions side by side (the paper's Figures 9-10 analogue).
"""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from identification.recording import load_recording
from submodels.io import atomic_open, jsonable, write_json_atomic, write_text_atomic
from submodels.settings import load_settings
from workbench.report import Figure, Report, Section, Table, new_figure
from workbench.study import (
    MULTIPLE,
    POLICIES,
    QUANTITIES,
    SINGLE,
    across_subjects,
    chosen_budget,
    compare_policies,
    learning_curves,
    observations,
)

#: The per-row columns of ``study.csv`` (lists are joined with "; ").
CSV_COLUMNS = ("subject", "gain_n", "setting", "policy", "seed", "fold", "human_action_mse_n2", "tracking_mse_deg2",
               "completion", "rest_fraction", "session_human_action_mse_n2", "session_human_action_rms_fraction",
               "session_tracking_mse_deg2", "session_completion", "session_safety_trips", "spec_passed",
               "failing_checks", "run_dir", "session")


def _reward_label(setting: int) -> str:
    reward = load_settings()[setting].reward
    return "effort-weighted" if reward.effort > reward.comfort else "comfort-weighted"


def study_statistics(study: Mapping[str, Any]) -> dict[str, Any]:
    """The derived numbers of a study record: observations, across-subject statistics, policy comparison."""
    rows = study["rows"]
    return {"observations": [o.to_dict() for o in observations(study)],
            "across_subjects": {q: [{"policy": p, "setting": n, "mean": st["mean"].to_dict(),
                                     "cv": None if st["cv"] is None else st["cv"].to_dict()}
                                    for (p, n), st in across_subjects(rows, q).items()] for q in QUANTITIES},
            "comparison": compare_policies(rows, study.get("rule", "seeds")),
            "learning_curves": (curves := learning_curves(list(rows) + list(study.get("curve_rows") or ()))),
            "chosen_budgets": {p: chosen_budget(pts) for p, pts in curves.items() if len(pts) > 1}}


# ---------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------
def cells_table(rows: Sequence[Mapping[str, Any]]) -> Table:
    """Per subject x setting x policy: the evaluation means (over seeds) and the session verdicts."""
    groups: dict[tuple[str, int, str], list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["subject"], r["setting"], r["policy"]), []).append(r)
    recs = []
    for (subject, n, policy), rs in groups.items():
        passed = sum(1 for r in rs if r["spec_passed"])
        failing = next((r["failing_checks"] for r in rs if not r["spec_passed"]), [])

        def mean(q: str) -> float | None:
            v = [r[q] for r in rs if r.get(q) is not None]
            return float(np.mean(v)) if v else None
        recs.append({"subject": subject, "setting": n, "policy": policy, "human_action_mse_n2": mean(
            "human_action_mse_n2"), "tracking_mse_deg2": mean("tracking_mse_deg2"), "completion": mean("completion"),
            "session_tracking_mse_deg2": mean("session_tracking_mse_deg2"),
            "session_human_action_rms_fraction": mean("session_human_action_rms_fraction"),
            "spec": ("pass" if passed == len(rs) else "FAIL") if len(rs) == 1 else f"{passed}/{len(rs)} pass",
            "failing_check": "; ".join(failing) or None})
    return Table.from_records("cells", "Per subject, setting and policy", recs, note=(
        "Human action MSE, tracking MSE and completion (share of episodes without a mechanical stop): means over "
        "the greedy evaluation episodes (and the seeds). Session columns and the verdict: one simulated session "
        "per seed checked against the design specification; the failing check of the first failing seed."))


def spread_table(study: Mapping[str, Any], stats: Mapping[str, Any]) -> Table:
    """Across subjects per setting and policy: mean and coefficient of variation of each quantity."""
    recs: dict[tuple[str, int], dict[str, Any]] = {}
    for q in QUANTITIES:
        for e in stats["across_subjects"][q]:
            row = recs.setdefault((e["policy"], e["setting"]), {"setting": e["setting"],
                                                                  "reward": _reward_label(e["setting"]),
                                                                  "policy": e["policy"]})
            row[f"{q}_mean"] = e["mean"]["mean"]
            row[f"{q.rsplit('_', 1)[0]}_coefficient_of_variation"] = None if e["cv"] is None else e["cv"]["mean"]
    ordered = sorted(recs.values(), key=lambda r: (r["setting"], POLICIES.index(r["policy"])))
    return Table.from_records("across-subjects", "Across subjects, per setting", ordered, note=(
        "Mean over subjects and coefficient of variation (sample standard deviation over the mean), each taken "
        f"within a seed and averaged over {len(study['seeds'])} seed(s); study.json has the 95 % intervals."))


def _column(policy: str) -> str:
    return policy.replace("-", "_")


def comparison_table(comp: Mapping[str, Any]) -> Table:
    """The strategies per setting: failing sessions and worst-subject tracking MSE of each policy present."""
    policies = comp.get("policies") or [p for p in POLICIES if p in comp["failures"]]
    recs = []
    for n, w in comp["worst_tracking"].items():
        rec: dict[str, Any] = {"setting": n}
        rec.update({f"failures_{_column(p)}": sum(w["failures"][p]) for p in policies})
        rec.update({f"worst_tracking_mse_{_column(p)}_deg2": float(np.mean(w[p])) for p in policies})
        rec["multiple_model_lower_worst_tracking"] = w["verdict"]
        recs.append(rec)
    recs.append({"setting": "all", **{f"failures_{_column(p)}": sum(comp["failures"][p]) for p in policies},
                 "multiple_model_lower_worst_tracking": None})
    return Table.from_records("comparison", "The strategies per setting", recs, note=(
        "Failures: sessions failing the specification, summed over subjects (and seeds). Worst-subject tracking "
        "MSE: the largest evaluation tracking MSE over the subjects, mean over seeds. Verdict: the multiple-model "
        "policy's worst-subject tracking MSE is lower than the single-model one's (holds / reversed / mixed over "
        "seeds; not tested without both)."))


def strategies_table(study: Mapping[str, Any], comp: Mapping[str, Any],
                     chosen: Mapping[str, int | None] | None = None) -> Table:
    """Each strategy's pass rate over its held-out cells per seed, with the 95 % interval over seeds, and its cost."""
    steps = study.get("per_subject_steps") or {}
    budget = study.get("budget") or {}
    recs = []
    for p in comp.get("policies") or []:
        r = comp["pass_rate"][p]
        ci = r.get("ci95")
        recs.append({"strategy": p, "cells_per_seed": ", ".join(str(c) for c in r["cells"]),
                     "failing_per_seed": ", ".join(str(f) for f in comp["failures"][p]),
                     "pass_rate_per_seed": ", ".join(f"{x:.3f}" for x in r["per_seed"]),
                     "pass_rate_mean": r.get("mean"), "pass_rate_ci95": None if ci is None else
                     f"[{ci[0]:.3f}, {ci[1]:.3f}]",
                     "decisions_per_new_subject": steps.get(p, 0),
                     "budget_from_its_curve": (chosen or {}).get(p),
                     "decisions_trained_once": budget.get("steps") if p in (SINGLE, MULTIPLE) else None})
    return Table.from_records("strategies", "A policy for a new subject: the strategies", recs, note=(
        "single-model: the policy trained on the reference subject, tested on every subject; multiple-model: the "
        "fold's policy trained over the bank of the other folds' subjects, zero-shot; own-model: trained on the "
        f"held-out subject's identified model{_own_banks_note(study)}; fine-tuned: the fold's bank policy "
        "warm-started on the held-out subject's model. Decisions per new subject: the training a new subject costs "
        "(0 for a policy trained once, whose cost is amortised over the subjects it serves). Budget from its curve: the smallest tested "
        "budget whose mean pass rate is within one cell of its curve's best (where the curve stops improving). "
        "Interval: 95 % Student-t over seeds." + _bank_training_note(study)))


def _own_banks_note(study: Mapping[str, Any]) -> str:
    """Which human PD bank the own-model policies trained with: the one designed on their subject's model
    (``study["controllers"]``), or, in a record written before the study designed them, the setting's."""
    return (" with the human PD bank designed on it (Step 0)" if study.get("controllers") else
            " on the setting's banks")


def _bank_training_note(study: Mapping[str, Any]) -> str:
    """How the bank policy drew its training episodes (``study["bank_training"]``; absent in a record written before
    the option existed, whose bank policies trained on cluster weights without copies)."""
    bt = {"member_weights": "cluster", "perturb": 0, **dict(study.get("bank_training") or {})}
    shares = "each member's cluster weight" if bt["member_weights"] == "cluster" else "an equal share per member"
    extra = f", and {bt['perturb']} perturbed copies of each member within its cluster's spread" if bt["perturb"] else ""
    return f" The bank policy's episodes: {shares}{extra}."


def redesign_table(redesigns: Sequence[Mapping[str, Any]]) -> Table:
    """Step 3 outcomes: before and after checks, the re-identified gain."""
    recs = [{"subject": d["subject"], "setting": d["setting"], "seed": d.get("seed"), "policy": d.get("policy"),
             "outcome": d["outcome"],
             "before": "; ".join(d.get("before") or []) or None,
             "after": None if d.get("after") is None else ("; ".join(d["after"]) or "every check passes"),
             "reidentified_gain_n": d.get("reidentified_gain_n"), "reason": d.get("reason"),
             "report": d.get("report")} for d in redesigns]
    return Table.from_records("redesign", "Redesign outcomes (Step 3)", recs, columns=(
        "subject", "setting", "seed", "policy", "outcome", "before", "after", "reidentified_gain_n", "reason",
        "report"), note=(
        "Each failing (subject, setting, seed) of the best strategy (the fewest failures), strongest subject first: "
        "re-identified from its session (the subject's plant and calibration kept), banks redesigned, retrained "
        "from the failing policy, and the new design simulated on the re-identified model and re-checked."))


def subjects_table(study: Mapping[str, Any]) -> Table:
    """Step 0: each subject's identified biofeedback sub-model and fold."""
    recs = [{"subject": s, "structure": d["structure"], **d["biofeedback"],
             "max_pressure_difference_n": d["max_pressure_difference_n"], "fold": d["fold"],
             "recordings": len(d["recordings"])} for s, d in study["subjects"].items()]
    return Table.from_records("subjects", "Identified subjects (Step 0)", recs)


def folds_table(study: Mapping[str, Any]) -> Table:
    """Each fold's tested subjects and the bank it was tested on (which never contains them)."""
    recs = [{"fold": f["fold"], "tested": ", ".join(f["tested"]),
             "bank": "; ".join(f"{rep} (w {w:.2f}, {g:.3g} N: {', '.join(m)})" for rep, w, g, m in
                               zip(f["representatives"], f["weights"], f["gains_n"], f["members"]))}
            for f in study["folds"]]
    return Table.from_records("folds", "Folds and their model banks", recs, note=(
        "Bank entries: representative (cluster weight, identified gain: members). The multiple-model policy of a "
        "fold is trained over its bank and tested on the fold's subjects only."))


def observations_table(obs: Sequence[Mapping[str, Any]]) -> Table:
    recs = [{"observation": o["id"], "claim": o["claim"], "verdict": o["verdict"], "paper": o["paper"],
             "evidence": o["evidence"]} for o in obs]
    return Table.from_records("observations", "The paper's observations, measured", recs)


# ---------------------------------------------------------------------------------------------
# Plots
# ---------------------------------------------------------------------------------------------
def plot_outcomes(study: Mapping[str, Any]) -> Any:
    """One panel per setting: every subject's session tracking MSE and effort against the specification.

    Subjects on the x axis in order of identified gain; one marker per strategy (circles single-model,
    squares multiple-model, diamonds own-model, triangles fine-tuned; first seed); hollow red markers
    fail the specification.
    """
    spec, settings = study["spec"], study["settings"]
    subjects = sorted(study["subjects"], key=lambda s: study["subjects"][s]["gain_n"])
    seed0 = min(study["seeds"])
    fig = new_figure((2.6 * len(settings) + 1.0, 5.2))
    axes = fig.subplots(2, len(settings), sharex=True, sharey="row", squeeze=False)
    x = {s: i for i, s in enumerate(subjects)}
    for j, n in enumerate(settings):
        for k, (policy, marker) in enumerate(zip(POLICIES, "osD^")):
            colour = f"C{k}"
            cells = [r for r in study["rows"] if r["setting"] == n and r["policy"] == policy and r["seed"] == seed0]
            for row, q in enumerate(("session_tracking_mse_deg2", "session_human_action_rms_fraction")):
                for r in cells:
                    ok = r["spec_passed"]
                    axes[row, j].plot(x[r["subject"]] + (k - 1.5) * 0.2, max(r[q], 1e-6), marker, ms=5,
                                      mfc=colour if ok else "none", mec=colour if ok else "red",
                                      label=policy if r is cells[0] and row == 0 else None)
        axes[0, j].axhline(spec["max_tracking_mse_deg2"], color="k", ls="--", lw=0.8)
        for lim in (spec["min_human_action_rms_fraction"], spec["max_human_action_rms_fraction"]):
            axes[1, j].axhline(lim, color="k", ls="--", lw=0.8)
        axes[0, j].set_title(f"setting {n} ({_reward_label(n).split('-')[0]})", fontsize=9)
        axes[0, j].set_yscale("log")
        axes[1, j].set_xticks(range(len(subjects)))
        axes[1, j].set_xticklabels(subjects, rotation=90, fontsize=7)
    axes[0, 0].set_ylabel("tracking MSE [deg²]")
    axes[1, 0].set_ylabel("RMS effort / dp_max")
    axes[0, 0].legend(fontsize=7, loc="upper left")
    fig.suptitle("Every subject's session against the specification (dashed: limits; hollow red: fails)",
                 fontsize=10)
    fig.set_layout_engine("constrained")
    return fig


def plot_traces(study: Mapping[str, Any], setting: int, subjects: Sequence[str]) -> Any | None:
    """The single-model policy's sessions (first seed) of ``subjects`` on ``setting``: indicator, dp, angle."""
    seed0 = min(study["seeds"])
    found = {r["subject"]: r["session"] for r in study["rows"] if r["policy"] == SINGLE and r["setting"] == setting
             and r["seed"] == seed0 and r["subject"] in subjects}
    if not found or not all(Path(p).is_file() for p in found.values()):
        return None
    fig = new_figure((8.0, 6.0))
    axes = fig.subplots(3, 1, sharex=True)
    for i, s in enumerate(subjects):
        if s not in found:
            continue
        rec = load_recording(found[s])
        t, c = rec.time_s, rec.columns
        label = f"{s} (gain {study['subjects'][s]['gain_n']:.3g} N)"
        axes[0].step(t, c["vr_indicator"], where="post", lw=1, color=f"C{i}", label=label)
        axes[1].plot(t, rec.pressure_difference_n, lw=0.8, color=f"C{i}")
        axes[2].plot(t, c["pedal_angle_deg"], lw=0.8, color=f"C{i}")
        if i == 0:
            axes[2].plot(t, c["ref_angle_deg"], "k--", lw=0.8, label="reference")
    axes[0].set_ylabel("indicator")
    axes[1].set_ylabel("dp [N]")
    axes[2].set_ylabel("angle [deg]")
    axes[2].set_xlabel("time [s]")
    axes[0].legend(fontsize=7, loc="upper right")
    axes[2].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"Setting {setting}, policy trained on {study['reference']}: one session per subject", fontsize=10)
    fig.set_layout_engine("constrained")
    return fig


def _figure(id: str, title: str, fig: Any, caption: str) -> Figure:
    """A report figure from a matplotlib figure (PNG for the Markdown, SVG for the page), nothing global."""
    png, svg = io.BytesIO(), io.BytesIO()
    fig.savefig(png, format="png", dpi=90)
    fig.savefig(svg, format="svg", metadata={"Date": None})
    return Figure(id, title, png.getvalue(), caption, svg.getvalue())


# ---------------------------------------------------------------------------------------------
# The report
# ---------------------------------------------------------------------------------------------
def _summary(study: Mapping[str, Any]) -> tuple[str, ...]:
    b, n = study["budget"], len(study["subjects"])
    loo = len(study["folds"]) == n
    folds = (f"leave-one-out ({n} folds)" if loo else
             f"{len(study['folds'])} folds (subjects dealt round-robin in name order)")
    t, load = study["timings_s"], study["load_average"]
    return (f"{n} subjects, identified from their recordings (Step 0). Single-model policy: trained on "
            f"{study['reference']}'s identified model (the paper's subject 1), one per setting and seed, tested on "
            f"every subject. Multiple-model policy: {folds}; each fold's policy is trained over a model bank of "
            f"the subjects outside the fold (at most {b['clusters']} representatives, the agents observing the "
            "MMAE posterior over the bank) and tested on the fold's subjects, so no subject is tested on a bank "
            "that contains it." + _bank_training_note(study),
            f"Settings {study['settings']}, {len(study['seeds'])} seed(s), {b['steps']} training decisions per "
            f"policy (both kinds alike), {b['episodes']} greedy evaluation episodes and one simulated session per "
            f"test, checked against the design specification '{study['spec']['name']}'.",
            f"Wall-clock time {study['wall_time_s']:.0f} s (" + ", ".join(f"{k} {v:.0f} s" for k, v in t.items())
            + f") with {study['workers']} worker(s), backend {study['backend']}; load average (1 min) "
            f"{load['start'][0]:.2f} at the start and {load['end'][0]:.2f} at the end on {load['cpus']} CPUs.")


def plot_learning_curves(curves: Mapping[str, Sequence[Mapping[str, Any]]]) -> Any:
    """Pass rate over held-out cells and worst-cell tracking MSE against training decisions per new subject.

    One line per strategy (a policy trained once is one point at 0 decisions per subject); error bars: the
    95 % interval over seeds where there are several.
    """
    fig = new_figure((8.0, 3.4))
    axes = fig.subplots(1, 2, sharex=True)
    for k, (policy, marker) in enumerate(zip(POLICIES, "osD^")):
        pts = curves.get(policy) or []
        if not pts:
            continue
        x = [pt["decisions_per_subject"] for pt in pts]
        for ax, key in zip(axes, ("pass_rate_estimate", "worst_tracking_estimate")):
            est = [pt[key] for pt in pts]
            if any(e is None for e in est):
                continue
            y = [e["mean"] for e in est]
            err = [[m - (e["ci95"] or [m, m])[0] for m, e in zip(y, est)],
                   [(e["ci95"] or [m, m])[1] - m for m, e in zip(y, est)]]
            ax.errorbar(x, y, yerr=err, marker=marker, ms=5, lw=1, capsize=2, color=f"C{k}", label=policy)
    axes[0].set_ylabel("pass rate over held-out cells")
    axes[0].set_ylim(-0.02, 1.02)
    axes[1].set_ylabel("worst-cell tracking MSE [deg²]")
    axes[1].set_yscale("log")
    largest = max([pt["decisions_per_subject"] for pts in curves.values() for pt in pts] + [1_000])
    ticks = [0] + [10 ** k for k in range(3, int(math.log10(largest)) + 2)]
    for ax in axes:
        ax.set_xscale("symlog", linthresh=1_000, linscale=0.5)
        ax.set_xlim(-150, largest * 2.0)
        ax.set_xticks(ticks, ["0"] + [f"1e{k}" for k in range(3, 3 + len(ticks) - 1)])
        ax.set_xlabel("training decisions per new subject")
    axes[0].legend(fontsize=7, loc="lower right")
    fig.suptitle("What a new subject costs: the strategies' learning curves", fontsize=10)
    fig.set_layout_engine("constrained")
    return fig


def _figures(study: Mapping[str, Any], strongest: Mapping[str, Any] | None,
             curves: Mapping[str, Sequence[Mapping[str, Any]]] | None = None) -> list[Figure]:
    """The learning curves, the outcome panels, and the strongest subject's sessions against the reference
    subject's: on the setting of observation (c), and on the first other setting it fails with the
    single-model policy."""
    figs = [_figure("study-learning-curves", "Learning curves per new subject", plot_learning_curves(curves),
                    "pass rate and worst-cell tracking MSE against the training each new subject costs")
            ] if curves else []
    figs.append(_figure("study-outcomes", "Every subject's outcome per setting", plot_outcomes(study),
                        "session tracking MSE and RMS effort of each subject (by identified gain), first seed"))
    if not strongest:
        return figs
    top, ref = strongest["subject"], strongest["reference"]
    failing = sorted(r["setting"] for r in study["rows"] if r["subject"] == top and r["policy"] == SINGLE
                     and r["seed"] == min(study["seeds"]) and not r["spec_passed"] and r["setting"] != strongest[
                         "setting"])
    for i, n in enumerate([strongest["setting"]] + failing[:1]):
        tr = plot_traces(study, n, [ref, top])
        if tr is not None:
            figs.append(_figure("study-traces" + ("" if i == 0 else f"-s{n}"), f"{top} vs {ref}, setting {n}", tr,
                                f"the policy trained on {ref}" + ("" if i == 0 else f" ({top} fails setting {n})")))
    return figs


def build_study_report(study: Mapping[str, Any], stats: Mapping[str, Any]) -> Report:
    """The :class:`workbench.report.Report` of a study record and its :func:`study_statistics`."""
    obs = stats["observations"]
    figs = _figures(study, next((o["values"] for o in obs if o["id"] == "c" and o["values"]), None),
                    stats.get("learning_curves"))
    comp = stats["comparison"]
    sections = [
        Section("summary", "Protocol", paragraphs=_summary(study)),
        Section("observations", "The paper's observations", paragraphs=(
            "Each verdict is measured here, whichever way it comes out: holds, reversed (the opposite holds) or "
            "mixed (the seeds disagree).",), tables=(observations_table(obs),)),
        Section("comparison", "A policy for a new subject: the strategies compared", paragraphs=(
            "Spec failures per seed: " + "; ".join(f"{p} {comp['failures'][p]}" for p in comp["policies"]) +
            f". 'The multiple-model policy has no more failures than the single-model one': "
            f"{comp['failures']['verdict']}.",),
                tables=(strategies_table(study, comp, stats.get("chosen_budgets")), comparison_table(comp))),
        Section("spread", "Across subjects: mean and spread", tables=(spread_table(study, stats),)),
        Section("redesign", "Redesign of the failing sessions", tables=(redesign_table(study["redesigns"]),)),
        Section("plots", "Plots", figures=tuple(figs)),
        Section("cells", "Every subject, setting and policy", tables=(cells_table(study["rows"]),)),
        Section("subjects", "Subjects and folds", tables=(subjects_table(study), folds_table(study))),
    ]
    return Report("Study over subjects: a policy for each new subject", tuple(sections),
                  meta={"schema": study["schema"]})


def csv_rows(rows: Sequence[Mapping[str, Any]]) -> Table:
    """``study.csv``: one row per subject x setting x policy x seed (:data:`CSV_COLUMNS`)."""
    flat = [{c: ("; ".join(r[c]) if isinstance(r.get(c), list) else r.get(c)) for c in CSV_COLUMNS} for r in rows]
    return Table.from_records("study", "Study rows", flat, columns=CSV_COLUMNS)


def write_study_report(out: str | Path, study: Mapping[str, Any], stats: Mapping[str, Any] | None = None
                       ) -> dict[str, Path]:
    """Write ``study.md``, ``study.html``, ``study.csv``, ``study.json`` and ``images/`` into ``out``.

    ``stats``: :func:`study_statistics` of ``study`` when already computed.
    """
    out = Path(out)
    stats = stats if stats is not None else study_statistics(study)
    report = build_study_report(study, stats)
    for fig in report.figures():
        with atomic_open(out / "images" / f"{fig.id}.png", "wb") as fh:
            fh.write(fig.png)
        with atomic_open(out / "images" / f"{fig.id}.svg", "wb") as fh:
            fh.write(fig.svg or b"")
    return {"json": write_json_atomic(out / "study.json", jsonable({**study, **stats})),
            "csv": write_text_atomic(out / "study.csv", csv_rows(study["rows"]).to_csv()),
            "md": write_text_atomic(out / "study.md", report.to_markdown()),
            "html": write_text_atomic(out / "study.html", report.to_html())}


__all__ = ["CSV_COLUMNS", "study_statistics", "cells_table", "spread_table", "comparison_table", "strategies_table", "redesign_table", "plot_learning_curves",
           "subjects_table", "folds_table", "observations_table", "plot_outcomes", "plot_traces",
           "build_study_report", "csv_rows", "write_study_report"]

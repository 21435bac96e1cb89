"""Report sections built from the JSON forms of the workflows' result objects.

Each builder takes what a result object serialises to (a subject model file, a ``CONTROLLERS.json``,
a training run's metrics lines, evaluation rows, session traces, specification checks) and
returns a :class:`workbench.report.Section`. No builder computes science of its own beyond
arranging numbers and drawing them; the one exception is the measured-versus-simulated
identification plot, which replays the identified model on the recording through the
sub-models' own ``simulate`` methods (:func:`fit_replays`).

The paper's numbers shown beside ours and the paper's relations come from :mod:`rl.tables` (the
bundled settings file's Table 2 values and the paper's Table 3; its settings told by reward weights
and banks, not by number).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from identification.recording import find_segments, load_recording
from rl.tables import as_setting, gains_text, relation_sentences, setting_order, table3_row
from submodels.settings import AGENTS, RewardWeights
from submodels.subject import SubjectModel
from workbench.report import Figure, Section, Table, new_figure

def _num(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None


# ---------------------------------------------------------------------------------------------
# Overview and provenance
# ---------------------------------------------------------------------------------------------
def provenance_section(artifacts: Sequence[Mapping[str, Any]], *, versions: Mapping[str, str] | None = None,
                       notes: Sequence[str] = ()) -> Section:
    """Inputs of the report with checksums (manifest entries) and package versions."""
    rows = [{"artifact": a.get("path"), "kind": a.get("kind"), "sha256": str(a.get("sha256", ""))[:16],
             "seed": a.get("seed"), "command": a.get("command"), "created_utc": a.get("created_utc")}
            for a in artifacts]
    tables = [Table.from_records("provenance", "Artifacts this report was made from", rows,
                                 columns=["artifact", "kind", "sha256", "seed", "command", "created_utc"],
                                 note="sha256: first 16 hex digits; full checksums, inputs and parameters "
                                      "are in the subject's manifest.json.")]
    if versions:
        tables.append(Table("versions", "Software versions", ("package", "version"),
                            tuple((k, v) for k, v in versions.items())))
    return Section("provenance", "Provenance", paragraphs=tuple(notes), tables=tuple(tables))


# ---------------------------------------------------------------------------------------------
# Identification
# ---------------------------------------------------------------------------------------------
def fit_replays(model: SubjectModel, recordings: Sequence[str | Path], *,
                max_segments: int = 4) -> list[dict[str, Any]]:
    """Replay an identified model on its recordings' segments: measured vs simulated signals.

    Biofeedback segments: the indicator through :meth:`BiofeedbackModel.simulate` against the
    measured pressure difference (offset by the segment's initial value). Plant segments: the
    measured motor torque through :meth:`PedalParams.simulate` from the measured initial angle
    (velocity from the first difference) against the measured angle.

    Returns
    -------
    list of dict
        ``{"kind", "title", "time_s", "measured", "simulated", "ylabel", "fit_percent"}``.
    """

    out: list[dict[str, Any]] = []
    counts = {"biofeedback": 0, "plant": 0}
    for path in recordings:
        rec = load_recording(path)
        dt = rec.dt_s
        for seg in find_segments(rec):
            if counts[seg.kind] >= max_segments // 2 or seg.n_samples < 10:
                continue
            sl = slice(seg.start, seg.stop)
            t = rec.time_s[sl]
            if seg.kind == "biofeedback":
                meas = rec.pressure_difference_n[sl]
                sim = model.biofeedback.simulate(rec.indicator[sl], dt) + meas[0]
                ylabel = "dp [N]"
            else:
                ang = rec.angle_rad[sl]
                x0 = (float(ang[0]), float((ang[1] - ang[0]) / dt))
                x = model.plant.simulate(rec.motor_torque_nm[sl], dt, x0=x0)
                meas, sim = np.degrees(ang), np.degrees(x[:-1, 0])
                ylabel = "angle [deg]"
            err = np.linalg.norm(meas - sim)
            spread = np.linalg.norm(meas - meas.mean())
            fit = 100.0 * (1.0 - err / spread) if spread > 0 else float("nan")
            counts[seg.kind] += 1
            out.append({"kind": seg.kind, "title": f"{seg.kind} segment, {Path(rec.path).name} lines "
                                                   f"{seg.lines[0]}-{seg.lines[1]}",
                        "time_s": t, "measured": meas, "simulated": sim, "ylabel": ylabel, "fit_percent": fit})
    return out


def _param_rows(block: Mapping[str, Any], label: str) -> list[dict[str, Any]]:
    params = block.get("params", {}) or {}
    std = block.get("std", {}) or {}
    rows = []
    for name, value in params.items():
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            s = _num(std.get(name))
            rows.append({"sub-model": label, "parameter": name, "value": float(value), "std": s,
                         "relative_std_percent": None if s is None or value == 0 else 100 * s / abs(value)})
        elif isinstance(value, str):
            rows.append({"sub-model": label, "parameter": name, "value": value, "std": None,
                         "relative_std_percent": None})
    return rows


def identification_section(model: Mapping[str, Any], replays: Sequence[Mapping[str, Any]] = (), *,
                           model_label: str = "") -> Section:
    """Identified sub-models: parameters with std, fit statistics, measured vs simulated plots.

    Parameters
    ----------
    model : mapping
        A ``dammrl.submodels/1`` model (as written by ``workbench identify``).
    replays : sequence of mapping
        :func:`fit_replays` output.
    """
    bio = model.get("biofeedback", {}) or {}
    plant = model.get("plant", {}) or {}
    rows = _param_rows(bio, f"biofeedback ({bio.get('structure', '?')})") + _param_rows(plant, "plant")
    t_params = Table.from_records("identified-parameters", "Identified parameters (std from the Jacobian at the "
                                  "optimum)", rows,
                                  columns=["sub-model", "parameter", "value", "std", "relative_std_percent"])
    fit_rows = []
    for cand in model.get("candidates", []) or []:
        fit_rows.append({"sub-model": f"biofeedback {cand.get('structure', '?')}",
                         "selected": cand.get("structure") == bio.get("structure"),
                         "fit_percent": _num(cand.get("fit_percent")), "aic": _num(cand.get("aic"))})
    if not fit_rows:
        fit_rows.append({"sub-model": f"biofeedback {bio.get('structure', '?')}", "selected": True,
                         "fit_percent": _num(bio.get("fit_percent")), "aic": _num(bio.get("aic"))})
    fit_rows.append({"sub-model": "plant", "selected": True, "fit_percent": _num(plant.get("fit_percent")),
                     "aic": _num(plant.get("aic"))})
    t_fit = Table.from_records("identification-fit", "Validation fit (NRMSE %, held-out segment) and AIC",
                               fit_rows, columns=["sub-model", "selected", "fit_percent", "aic"])
    figs = []
    if replays:
        n = len(replays)
        fig = new_figure((9, 2.3 * n))
        axes = fig.subplots(n, 1, squeeze=False)
        for ax, r in zip(axes[:, 0], replays):
            ax.plot(r["time_s"], r["measured"], color="0.3", lw=1.0, label="measured")
            ax.plot(r["time_s"], r["simulated"], color="tab:orange", lw=1.2, label="simulated (identified model)")
            ax.set_ylabel(r["ylabel"])
            fit = r.get("fit_percent")
            ax.set_title(f"{r['title']} (replay fit {fit:.1f} %)" if fit is not None and math.isfinite(fit)
                         else r["title"], fontsize=9)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper right")
        axes[-1, 0].set_xlabel("time [s]")
        fig.tight_layout()
        figs.append(Figure.from_matplotlib("identification-fits", "Measured vs simulated", fig,
                                           "the identified model replayed open-loop on the recording's segments"))
    paras = [f"Subject model {model_label or model.get('subject', '')}: biofeedback structure "
             f"{bio.get('structure', '?')}, chosen by validation fit and AIC among "
             f"{len(model.get('candidates', []) or [bio])} candidate structure(s)."]
    return Section("identification", "Identification", paragraphs=tuple(paras), tables=(t_params, t_fit),
                   figures=tuple(figs))


# ---------------------------------------------------------------------------------------------
# Bank design
# ---------------------------------------------------------------------------------------------
_MACHINE_COLS = ("phase_margin_deg", "gain_margin_db", "bandwidth_hz", "sim_overshoot_percent",
                 "tracking_ise_rad2_s", "tracking_rms_deg", "peak_torque_nm")
_HUMAN_COLS = ("indicator_level", "static_torque_nm", "peak_torque_nm", "bandwidth_hz", "noise_torque_std_nm")


def bank_section(bank: Mapping[str, Any], *, section_id: str = "bank", title: str = "Controller bank") -> Section:
    """Designed bank (``CONTROLLERS.json``, ``dammrl.controller-bank/1``): gains, metrics, constraints, presets."""
    rows = []
    for i, m in enumerate(bank.get("machine_pid", []) or []):
        g, met = m.get("gains", {}), m.get("metrics", {}) or {}
        row = {"controller": f"machine PID {i + 1}", "kp": g.get("kp"), "ki": g.get("ki"), "kd": g.get("kd"),
               "torque_budget_nm": m.get("torque_budget_nm")}
        row.update({c: met.get(c) for c in _MACHINE_COLS})
        cons = m.get("constraints_met", {}) or {}
        row["constraints_met"] = all(cons.values()) if cons else None
        rows.append(row)
    for p in (bank.get("presets", {}) or {}).get("machine_pid", []) or []:
        g, met = p.get("gains", {}), p.get("metrics", {}) or {}
        used = p.get("settings")
        used = ", ".join(str(n) for n in used) if isinstance(used, (list, tuple)) else used
        row = {"controller": f"paper preset (settings {used})", "kp": g.get("kp"), "ki": g.get("ki"),
               "kd": g.get("kd"), "torque_budget_nm": None}
        row.update({c: met.get(c) for c in _MACHINE_COLS})
        row["constraints_met"] = None
        rows.append(row)
    t_m = Table.from_records(f"{section_id}-machine", "Machine PID bank: designed members and the paper's presets", rows,
                             columns=["controller", "kp", "ki", "kd", "torque_budget_nm", *_MACHINE_COLS,
                                      "constraints_met"],
                             note="Margins of the exact 1 kHz discrete loop; ISE, RMS error and peak torque "
                                  "simulated on the exercise trajectory.")
    hrows = []
    for i, h in enumerate(bank.get("human_pd", []) or []):
        g, met = h.get("gains", {}), h.get("metrics", {}) or {}
        row = {"controller": f"human PD {i + 1}", "kp": g.get("kp"), "kd": g.get("kd"),
               "target_torque_nm": h.get("target_torque_nm")}
        row.update({c: met.get(c, h.get(c)) for c in _HUMAN_COLS})
        hrows.append(row)
    t_h = Table.from_records(f"{section_id}-human", "Human PD bank", hrows,
                             columns=["controller", "kp", "kd", "target_torque_nm", *_HUMAN_COLS])
    figs = []
    mm = [m.get("metrics", {}) or {} for m in bank.get("machine_pid", []) or []]
    pre = [p.get("metrics", {}) or {} for p in (bank.get("presets", {}) or {}).get("machine_pid", []) or []]
    pts = [(m.get("peak_torque_nm"), m.get("tracking_ise_rad2_s")) for m in mm]
    if pts and all(_num(a) is not None and _num(b) is not None for a, b in pts):
        fig = new_figure((6, 3.8))
        ax = fig.subplots()
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label="designed")
        ppts = [(p.get("peak_torque_nm"), p.get("tracking_ise_rad2_s")) for p in pre]
        ppts = [p for p in ppts if _num(p[0]) is not None and _num(p[1]) is not None]
        if ppts:
            ax.plot([p[0] for p in ppts], [p[1] for p in ppts], "s", label="paper presets")
        ax.set_xlabel("peak motor torque [N m]")
        ax.set_ylabel("tracking ISE [rad² s]")
        if all(p[1] > 0 for p in pts + ppts):
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend()
        figs.append(Figure.from_matplotlib(f"{section_id}-tradeoff", "Tracking ISE against peak torque", fig,
                                           "gentle to stiff: less torque leaves more of the work to the subject"))
    met = bank.get("all_constraints_met")
    paras = [f"Bank designed for subject {bank.get('subject', '?')}"
             f"{' from ' + str(bank.get('source_model')) if bank.get('source_model') else ''}; "
             f"all design constraints met: {'yes' if met else 'no' if met is not None else 'unknown'}."]
    return Section(section_id, title, paragraphs=tuple(paras), tables=(t_m, t_h), figures=tuple(figs))


def setting_section(setting: Mapping[str, Any], *, section_id: str, title: str, note: str = "") -> Section:
    """The sub-controller banks and reward of a setting (``Setting.to_dict()``), e.g. a paper preset."""

    rows = [{"controller": f"human PD {i + 1}", "kp": g[0], "ki": None, "kd": g[1]}
            for i, g in enumerate(setting.get("human_pd", []))]
    rows += [{"controller": f"machine PID {i + 1}", "kp": g[0], "ki": g[1], "kd": g[2]}
             for i, g in enumerate(setting.get("machine_pid", []))]
    reward = setting.get("reward") or {}
    label = RewardWeights(**reward).label() if reward else "?"
    t = Table.from_records(f"{section_id}-gains", "Sub-controller gains", rows, columns=["controller", "kp", "ki", "kd"])
    paras = [f"Setting {setting.get('number', '?')}, reward {label}. {setting.get('note', '')}".strip()]
    if note:
        paras.append(note)
    return Section(section_id, title, paragraphs=tuple(paras), tables=(t,))


# ---------------------------------------------------------------------------------------------
# Training curves
# ---------------------------------------------------------------------------------------------
def training_section(runs: Mapping[str, Sequence[Mapping[str, Any]]], *, section_id: str = "training") -> Section:
    """Training curves per agent: episodic return, losses, entropy, explained variance.

    Parameters
    ----------
    runs : mapping label -> metrics rows
        Per training run, its metrics JSONL rows (one per PPO update; keys as logged by
        :meth:`rl.ppo.DualAgentPPO.train_iteration`, e.g. ``losses/human/pg_loss``).
    """
    figs = []
    rows = []
    panels = (("pg_loss", "policy loss (eqs. 9-10)"), ("v_loss", "critic loss (eq. 8)"),
              ("entropy", "entropy K (eq. 11)"), ("explained_variance", "explained variance"))
    for k, (label, metrics) in enumerate(runs.items()):
        metrics = [m for m in metrics if isinstance(m, Mapping)]
        if not metrics:
            continue
        x = np.array([m.get("global_step", i) for i, m in enumerate(metrics)], dtype=float)
        fig = new_figure((10, 7.5))
        axes = fig.subplots(1 + len(panels) // 2, 2)
        ax0 = axes[0, 0]
        ret = np.array([_num(m.get("charts/episodic_return")) if _num(m.get("charts/episodic_return")) is not None
                        else np.nan for m in metrics])
        rew = np.array([_num(m.get("charts/rollout_reward_mean")) or np.nan for m in metrics])
        ax0.plot(x, ret, "o-", ms=3, label="episodic return (shared reward)")
        ax0.set_title("return", fontsize=9)
        ax0.grid(alpha=0.3)
        ax0.legend(fontsize=7)
        axes[0, 1].plot(x, rew, "o-", ms=3, color="tab:purple")
        axes[0, 1].set_title("mean reward per decision", fontsize=9)
        axes[0, 1].grid(alpha=0.3)
        for ax, (key, title) in zip(axes[1:].ravel(), panels):
            for agent, color in zip(AGENTS, ("goldenrod", "tab:green")):
                y = np.array([_num(m.get(f"losses/{agent}/{key}")) if _num(m.get(f"losses/{agent}/{key}"))
                              is not None else np.nan for m in metrics])
                ax.plot(x, y, "o-", ms=3, color=color, label=f"{agent} agent")
            ax.set_title(title, fontsize=9)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        for ax in axes[-1]:
            ax.set_xlabel("environment steps")
        fig.suptitle(f"Training curves: {label}", fontsize=11)
        fig.tight_layout()
        fid = f"{section_id}-{k + 1}"
        figs.append(Figure.from_matplotlib(fid, f"Training curves, {label}", fig,
                                           "per PPO update; human (virtual patient) and machine agents"))
        last = metrics[-1]
        finite = ret[np.isfinite(ret)]
        rows.append({"run": label, "updates": len(metrics), "environment_steps": int(x[-1]),
                     "first_return": float(finite[0]) if finite.size else None,
                     "last_return": float(finite[-1]) if finite.size else None,
                     "human_entropy": _num(last.get("losses/human/entropy")),
                     "machine_entropy": _num(last.get("losses/machine/entropy"))})
    t = Table.from_records("training-summary", "Training runs", rows,
                           columns=["run", "updates", "environment_steps", "first_return", "last_return",
                                    "human_entropy", "machine_entropy"])
    return Section(section_id, "Training", tables=(t,), figures=tuple(figs),
                   paragraphs=("Both agents learn from the one shared reward of eq. (5) (independent PPO "
                               "learners); the entropy term is applied as a bonus (SPEC section 3).",))


# ---------------------------------------------------------------------------------------------
# Tables 2 and 3
# ---------------------------------------------------------------------------------------------
def _gains(gs: Iterable[Sequence[float]]) -> list[str]:
    return [gains_text(g) for g in gs]


def tables_section(rows: Sequence[Mapping[str, Any]], settings: Mapping[Any, Mapping[str, Any]], *,
                   subject: str = "", budget_note: str = "") -> Section:
    """The Table 2 and Table 3 analogues beside the paper's numbers, and the paper's relations.

    Parameters
    ----------
    rows : sequence of mapping
        Evaluation rows ``{"setting", "value", "human_action_mse_n2", "tracking_mse_deg2",
        ["completion", "seed", "subject"]}``; several rows per setting (seeds) are averaged.
    settings : mapping setting label -> setting dict
        :meth:`submodels.settings.Setting.to_dict` of each setting in ``rows`` (gains, reward,
        ``paper_value``).
    """

    groups: dict[Any, list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault(r["setting"], []).append(r)

    def mean(rs, key):
        vals = [_num(r.get(key)) for r in rs]
        vals = [v for v in vals if v is not None]
        return sum(vals) / len(vals) if vals else None

    t2_rows, t3_rows = [], []
    stats: dict[Any, dict[str, float | None]] = {}
    parsed = {}
    for s in sorted(groups, key=setting_order):
        rs = groups[s]
        sd = settings.get(s) or settings.get(str(s)) or {}
        parsed[s] = as_setting(sd)
        reward = sd.get("reward") or {}
        label = RewardWeights(**reward).label() if reward else ""
        hp = _gains(sd.get("human_pd", [])) + ["", ""]
        mp = _gains(sd.get("machine_pid", [])) + ["", ""]
        st = {k: mean(rs, k) for k in ("value", "human_action_mse_n2", "tracking_mse_deg2", "completion")}
        stats[s] = st
        t2_rows.append({"setting": s, "reward": label, "human_pd_1": hp[0], "human_pd_2": hp[1],
                        "machine_pid_1": mp[0], "machine_pid_2": mp[1], "value": st["value"],
                        "paper_value": sd.get("paper_value"), "seeds": len(rs)})
        paper3 = table3_row(parsed[s])
        t3_rows.append({"setting": s, "human_action_mse_n2": st["human_action_mse_n2"],
                        "paper_human_action_mse": paper3.human_action_mse if paper3 else None,
                        "tracking_mse_deg2": st["tracking_mse_deg2"],
                        "paper_tracking_mse": paper3.tracking_mse_deg2 if paper3 else None,
                        "value": st["value"], "paper_value": paper3.value if paper3 else sd.get("paper_value"),
                        "completion": st["completion"]})
    note2 = ("value: mean greedy-evaluation episode return of eq. (5) with the SPEC's signs (-mu r_m - kappa r_c "
             "+ rho r_e); the paper's values use offsets and units it does not give, so compare the order, not "
             "the digits (SPEC section 6). " + budget_note).strip()
    t2 = Table.from_records("table2", "Table 2 analogue: settings, gains and training value", t2_rows,
                            columns=["setting", "reward", "human_pd_1", "human_pd_2", "machine_pid_1",
                                     "machine_pid_2", "value", "paper_value", "seeds"], note=note2)
    t3 = Table.from_records("table3", f"Table 3 analogue: MSEs{' of subject ' + subject if subject else ''} per "
                            "setting", t3_rows,
                            columns=["setting", "human_action_mse_n2", "paper_human_action_mse",
                                     "tracking_mse_deg2", "paper_tracking_mse", "value", "paper_value",
                                     "completion"],
                            note="human action: mean squared pressure difference front - back [N^2]; tracking: "
                                 "mean squared reference - angle [deg^2]; paper columns from its Table 3 "
                                 "(subject 1; units not stated there).")
    why = _why_table(groups, parsed, mean)
    return Section("tables", "Tables 2 and 3: ours beside the paper's", tables=(t2, t3) + why,
                   paragraphs=tuple(relation_sentences(stats, parsed)))


def _why_table(groups: Mapping[Any, Sequence[Mapping[str, Any]]], parsed: Mapping[Any, Any], mean) -> tuple:
    """Why each policy does what it does (the evaluation's :class:`rl.rollout.Behaviour`), where the rows have it."""
    rows = []
    for s in sorted(groups, key=setting_order):
        rs, setting = groups[s], parsed.get(s)
        if mean(rs, "rest_fraction") is None:
            continue
        w = setting.reward if setting is not None else None

        def weighted(key, weight):
            m = mean(rs, key)
            return None if m is None or w is None else weight * m
        rows.append({"setting": s, "tracking_term": weighted("reward_tracking_sum", -w.tracking if w else 0),
                     "comfort_term": weighted("reward_comfort_sum", -w.comfort if w else 0),
                     "effort_term": weighted("reward_effort_sum", w.effort if w else 0),
                     "indicator_changes_per_s": mean(rs, "indicator_changes_per_s"),
                     "followed_percent": _percent(mean(rs, "followed_fraction")),
                     "rest_percent": _percent(mean(rs, "rest_fraction")),
                     "human_action_mse_n2": mean(rs, "human_action_mse_n2"),
                     "tracking_mse_deg2": mean(rs, "tracking_mse_deg2")})
    if not rows:
        return ()
    return (Table.from_records(
        "why", "Why each policy does what it does", rows,
        columns=["setting", "tracking_term", "comfort_term", "effort_term", "indicator_changes_per_s",
                 "followed_percent", "rest_percent", "human_action_mse_n2", "tracking_mse_deg2"],
        note="the three terms of eq. (5) summed over the episode and weighted as in the reward (-mu r_m, "
             "-kappa r_c, +rho r_e; with the trip penalty they add up to the value); indicator changes per second; "
             "followed: the share of changes after which the new level stayed on show at least the subject's "
             "response time; rest: the share of the session shown indicator 0, i.e. no participation asked."),)


def _percent(x: float | None) -> float | None:
    return None if x is None else 100.0 * x


# ---------------------------------------------------------------------------------------------
# Comparison plots
# ---------------------------------------------------------------------------------------------
def comparison_section(traces: Sequence[Any], *, section_id: str = "comparison",
                       title: str = "Comparison plots per subject and setting") -> Section:
    """The paper's comparison plots, one per trace (:class:`workbench.report_traces.SessionTrace`)."""
    figs = []
    rows = []
    for k, tr in enumerate(traces):
        fig = tr.plot()
        figs.append(Figure.from_matplotlib(f"{section_id}-{k + 1}", f"Subject {tr.subject}, setting {tr.setting}",
                                           fig, f"{tr.source}: reference vs actual angle, human action, indicator, "
                                                f"machine sub-controller"))
        rows.append({"subject": tr.subject, "setting": tr.setting, "source": tr.source,
                     "duration_s": tr.duration_s, "completed": tr.completed,
                     "human_action_mse_n2": tr.human_action_mse_n2, "tracking_mse_deg2": tr.tracking_mse_deg2})
    t = Table.from_records(f"{section_id}-summary", "Plotted exercises", rows,
                           columns=["subject", "setting", "source", "duration_s", "completed",
                                    "human_action_mse_n2", "tracking_mse_deg2"])
    return Section(section_id, title, tables=(t,), figures=tuple(figs))


# ---------------------------------------------------------------------------------------------
# Specification checks (redesign)
# ---------------------------------------------------------------------------------------------
def spec_section(checks: Mapping[str, Mapping[str, Any]], *, section_id: str = "specification") -> Section:
    """Before/after specification checks (:meth:`workbench.session_spec.SpecCheck.to_dict` per label)."""
    labels = list(checks)
    names: list[str] = []
    for c in checks.values():
        names.extend(i["name"] for i in c["items"] if i["name"] not in names)
    rows = []
    for name in names:
        row: dict[str, Any] = {"quantity": name}
        for label in labels:
            item = next((i for i in checks[label]["items"] if i["name"] == name), None)
            row[f"{label}"] = None if item is None else item["value"]
            row[f"{label}_passes"] = None if item is None else item["passed"]
            row["limit"] = item["limit"] if item else row.get("limit")
        rows.append(row)
    cols = ["quantity", "limit"] + [x for label in labels for x in (label, f"{label}_passes")]
    t = Table.from_records("specification", "Design specification: " + " vs ".join(labels), rows, columns=cols)
    paras = [f"{label}: {'meets' if c['passed'] else 'FAILS'} the specification"
             f" ({c['spec'].get('name', '')})." for label, c in checks.items()]
    return Section(section_id, "Design specification check", paragraphs=tuple(paras), tables=(t,))


__all__ = ["provenance_section", "fit_replays", "identification_section", "bank_section", "setting_section",
           "training_section", "tables_section", "comparison_section", "spec_section"]

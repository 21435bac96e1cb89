"""The paper's Tables 2 and 3 and the relations it draws from them (SPEC section 6), defined once.

``workbench reproduce`` writes a :class:`TablesResult` (``tables.json``, ``tables.md``: the
:func:`relations` and :func:`rankings` below); the report's Tables 2/3 section
(:func:`workbench.report_sections.tables_section`) shows :func:`table3_row` beside its rows and
states :func:`relation_sentences`. Both use the same groups, pairs and paper numbers:

* A setting is one of the paper's by what it is, not by its number or label: its reward weights
  and both controller banks equal those of a setting of the bundled
  ``submodels/data/paper_settings.json`` (:func:`paper_setting`). Designed banks and user
  settings with other gains take no part in the paper's relations.
* The paper's settings present are grouped by their reward weights (:func:`reward_groups`); the
  group weighting effort most against comfort is the effort-weighted one, the group weighting
  comfort most the comfort-weighted one (:func:`effort_and_comfort`).
* Within each reward group, the two settings of the paper's Table 3 form the tested pair
  (lower paper value, higher paper value) (:func:`paper_tested_pairs`): 2/4 and 6/8 in the paper's
  numbering, the same settings under any other numbering.

Table 3's value column is the setting's ``paper_value`` in the settings data (the paper's Tables 2
and 3 give the same values); the settings data holds no MSEs, so those two columns are
:data:`PAPER_TABLE3_MSE`.

Our values are episode returns of eq. (5) with the SPEC's signs (``-mu r_m - kappa r_c + rho
r_e``), so they are negative where the paper's are positive; the paper's offsets and units are
not given. Only orderings and relations are compared, never digits.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Hashable, Mapping, NamedTuple, Sequence

from submodels.io import write_json_atomic, write_text_atomic
from submodels.settings import Setting, load_settings

if TYPE_CHECKING:  # rl.ppo imports torch; the report imports this module without it
    from rl.ppo import PPOConfig

#: The paper's Table 3 ("Comparison of MSE values of subject 1 for selected settings",
#: ``tab:comparison_mse``; SPEC section 6): human action MSE and tracking error MSE of the settings
#: it tested, by their number in the bundled paper settings file. The paper gives no units (ours:
#: N^2 and deg^2). The value column is each setting's ``paper_value``.
PAPER_TABLE3_MSE: dict[int, tuple[float, float]] = {
    2: (502.25, 308.80), 4: (468.17, 4.57), 6: (419.35, 2.29), 8: (460.84, 1.46)}

#: The compared quantities: (name in claims, key in results, unit).
_QUANTITIES = (("human action MSE", "human_action_mse", "N^2"), ("tracking error MSE", "tracking_mse_deg2", "deg^2"))


class Table3Row(NamedTuple):
    """One row of the paper's Table 3 (subject 1)."""

    human_action_mse: float
    tracking_mse_deg2: float
    value: float


# --------------------------------------------------------------------------------------------
# Which settings are the paper's, their groups and pairs
# --------------------------------------------------------------------------------------------
def _definition(setting: Setting) -> tuple[Any, ...]:
    """What makes a setting what it is: reward weights and both controller banks."""
    return setting.reward, setting.human_pd, setting.machine_pid


@functools.cache
def _paper_settings() -> dict[tuple[Any, ...], Setting]:
    return {_definition(s): s for s in load_settings().values()}


def paper_setting(setting: Setting | None) -> Setting | None:
    """The bundled paper setting with ``setting``'s reward weights and banks (whatever its number), or None."""
    return None if setting is None else _paper_settings().get(_definition(setting))


def table3_row(setting: Setting | None) -> Table3Row | None:
    """The paper's Table 3 row of ``setting`` (found by reward weights and banks), or None if the paper has none."""
    paper = paper_setting(setting)
    if paper is None or paper.number not in PAPER_TABLE3_MSE or paper.paper_value is None:
        return None
    return Table3Row(*PAPER_TABLE3_MSE[paper.number], paper.paper_value)


def as_setting(data: Mapping[str, Any] | Setting | None) -> Setting | None:
    """A :class:`Setting` from ``Setting.to_dict()`` (``number`` optional), or None where it is not a valid one."""
    if data is None or isinstance(data, Setting):
        return data
    try:
        return Setting.from_dict({"number": 0, **data})
    except (ValueError, TypeError):  # InputError is a ValueError
        return None


def setting_order(key: Any) -> tuple[int, Any, str]:
    """Sort key of settings keys: numbers in order, then labels."""
    return (0, key, "") if isinstance(key, int) else (1, 0, str(key))


def reward_groups(settings: Mapping[Hashable, Setting]) -> dict[str, list[Any]]:
    """Settings grouped by reward function (label e.g. ``r_m + r_c + 5 r_e``), each group in setting order."""
    groups: dict[str, list[Any]] = {}
    for k in sorted(settings, key=setting_order):
        groups.setdefault(settings[k].reward.label(), []).append(k)
    return groups


def _paper_groups(settings: Mapping[Hashable, Setting]) -> list[list[Any]]:
    """The reward groups of the paper's settings in ``settings``, most effort-weighted (against comfort) first."""
    paper = {k: s for k, s in settings.items() if paper_setting(s) is not None}
    groups = list(reward_groups(paper).values())

    def effort_ratio(keys: list[Any]) -> float:
        reward = paper[keys[0]].reward
        return reward.effort / max(reward.comfort, 1e-12)

    return sorted(groups, key=effort_ratio, reverse=True)


def effort_and_comfort(settings: Mapping[Hashable, Setting]) -> tuple[list[Any], list[Any]] | None:
    """The paper's settings under the effort-weighted and the comfort-weighted reward; None without both."""
    groups = _paper_groups(settings)
    return (groups[0], groups[-1]) if len(groups) > 1 else None


def paper_tested_pairs(settings: Mapping[Hashable, Setting]) -> list[tuple[Any, Any]]:
    """Per reward group (effort-weighted first), the paper's Table 3 settings as (lower, higher paper value)."""
    pairs = []
    for keys in _paper_groups(settings):
        tested = sorted((k for k in keys if table3_row(settings[k])), key=lambda k: table3_row(settings[k]).value)
        if len(tested) > 1:
            pairs.append((tested[0], tested[-1]))
    return pairs


def paper_table3(settings: Mapping[Hashable, Setting]) -> dict[Any, Table3Row]:
    """The paper's Table 3 rows of ``settings``, by their keys, in setting order."""
    rows = {k: table3_row(settings[k]) for k in sorted(settings, key=setting_order)}
    return {k: r for k, r in rows.items() if r is not None}


# --------------------------------------------------------------------------------------------
# Relations and rankings (pure: unit-tested on hand-made numbers)
# --------------------------------------------------------------------------------------------
@dataclass
class Relation:
    """One relation the paper draws, checked on the paper's numbers and on ours."""

    claim: str
    paper: bool | None
    here: bool
    detail: str

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def kendall_tau(a: Sequence[float], b: Sequence[float]) -> float:
    """Kendall's tau-a of two equally long sequences (ties count 0)."""
    n, s = len(a), 0
    for i in range(n):
        for j in range(i + 1, n):
            s += int(math.copysign(1, (a[i] - a[j]) * (b[i] - b[j]))) if (a[i] - a[j]) * (b[i] - b[j]) else 0
    return 2 * s / (n * (n - 1)) if n > 1 else float("nan")


def _span(keys: Sequence[Any]) -> str:
    """``1-4`` for consecutive setting numbers, else ``2, 4`` (or labels)."""
    if len(keys) > 1 and all(isinstance(k, int) for k in keys) and list(keys) == list(range(keys[0], keys[-1] + 1)):
        return f"{keys[0]}-{keys[-1]}"
    return ", ".join(map(str, keys))


def _mean(results: Mapping[Any, Mapping[str, Any]], keys: Sequence[Any], quantity: str) -> float | None:
    """Mean of ``results[k][quantity]`` over ``keys`` (missing values left out; None if none)."""
    vals = [results[k].get(quantity) for k in keys]
    vals = [v for v in vals if v is not None]
    return sum(vals) / len(vals) if vals else None


def _group_relations(results: Mapping[Any, Mapping[str, float]], groups: tuple[list[Any], list[Any]],
                     pairs: list[tuple[Any, Any]], paper: Mapping[Any, Table3Row]) -> list[Relation]:
    """Per quantity: the tested settings of the effort-weighted reward above those of the comfort-weighted one,
    and the effort-weighted group's mean above the comfort-weighted group's."""
    effort, comfort = groups
    (e_lo, e_hi), (c_lo, c_hi) = pairs
    tested = (e_lo, e_hi, c_lo, c_hi)
    out = []
    for name, q, unit in _QUANTITIES:
        p = {k: getattr(row, q) for k, row in paper.items()}
        d = {k: r[q] for k, r in results.items()}
        out.append(Relation(
            f"{name}: settings {e_lo} and {e_hi} (effort-weighted) above {c_lo} and {c_hi} (comfort-weighted)",
            min(p[e_lo], p[e_hi]) > max(p[c_lo], p[c_hi]), min(d[e_lo], d[e_hi]) > max(d[c_lo], d[c_hi]),
            f"here {', '.join(f'{k}: {d[k]:.4g}' for k in tested)} [{unit}]"))
        m_e, m_c = _mean(results, effort, q), _mean(results, comfort, q)
        out.append(Relation(
            f"{name}: mean over settings {_span(effort)} above mean over {_span(comfort)}", None, m_e > m_c,
            f"here {m_e:.4g} vs {m_c:.4g} [{unit}] (paper: only {', '.join(map(str, paper))} reported)"))
    return out


def relations(results: Mapping[Any, Mapping[str, float]], settings: Mapping[Hashable, Setting]) -> list[Relation]:
    """The paper's relations (SPEC section 6), each on the paper's numbers and on ``results``.

    ``results[k]`` has ``value``, ``human_action_mse``, ``tracking_mse_deg2`` for every key of
    ``settings``. The relations between the rewards need both rewards' Table 3 settings; the
    within-reward ones are drawn for each reward function present.
    """
    groups, pairs, paper = effort_and_comfort(settings), paper_tested_pairs(settings), paper_table3(settings)
    t = {k: r["tracking_mse_deg2"] for k, r in results.items()}
    v = {k: r["value"] for k, r in results.items()}
    out = _group_relations(results, groups, pairs, paper) if groups and len(pairs) == 2 else []
    for lo, hi in pairs:
        out.append(Relation(
            f"setting {hi} (higher paper value) tracks better than setting {lo}",
            paper[hi].tracking_mse_deg2 < paper[lo].tracking_mse_deg2, t[hi] < t[lo],
            f"here tracking {t[hi]:.4g} vs {t[lo]:.4g} [deg^2]"))
        out.append(Relation(
            f"setting {hi} has a higher value than setting {lo}",
            paper[hi].value > paper[lo].value, v[hi] > v[lo], f"here value {v[hi]:.6g} vs {v[lo]:.6g}"))
    for lab, keys in reward_groups(settings).items():
        best, worst = max(keys, key=v.get), min(keys, key=v.get)
        out.append(Relation(
            f"within {lab}: the highest-valued setting here ({best}) tracks better than the lowest-valued ({worst})",
            None, t[best] < t[worst], f"here tracking {t[best]:.4g} vs {t[worst]:.4g} [deg^2]"))
    return out


def relation_sentences(stats: Mapping[Any, Mapping[str, float | None]],
                       settings: Mapping[Hashable, Setting | None]) -> list[str]:
    """The paper's relations stated on our numbers, whichever way they come out (the report's paragraphs).

    Parameters
    ----------
    stats : mapping setting key -> mapping
        ``value``, ``human_action_mse_n2``, ``tracking_mse_deg2`` (None where not measured).
    settings : mapping setting key -> Setting or None
        The setting of each key of ``stats``; keys without one (or not a paper setting) take no part.
    """
    present = {k: settings[k] for k in stats if settings.get(k) is not None}
    results = {k: {"human_action_mse": s.get("human_action_mse_n2"), "tracking_mse_deg2": s.get("tracking_mse_deg2"),
                   "value": s.get("value")} for k, s in stats.items()}
    out = []
    groups = effort_and_comfort(present)
    if groups:
        effort, comfort = groups
        ha_e, ha_c = _mean(results, effort, "human_action_mse"), _mean(results, comfort, "human_action_mse")
        tr_e, tr_c = _mean(results, effort, "tracking_mse_deg2"), _mean(results, comfort, "tracking_mse_deg2")
        if None not in (ha_e, ha_c):
            out.append(f"Paper: human action is larger under the effort-weighted reward (setting{'s' * (len(effort) > 1)} {_span(effort)}) "
                       f"than under the comfort-weighted one ({_span(comfort)}). Here: {ha_e:.4g} vs {ha_c:.4g} N^2 — "
                       f"{'holds' if ha_e > ha_c else 'does not hold'}.")
        if None not in (tr_e, tr_c):
            out.append(f"Paper: tracking is worse under the effort-weighted reward. Here: tracking MSE {tr_e:.4g} vs "
                       f"{tr_c:.4g} deg^2 — {'holds' if tr_e > tr_c else 'does not hold'}.")
    for lo, hi in paper_tested_pairs(present):
        a, b = results[lo], results[hi]
        if None in (a["value"], b["value"], a["tracking_mse_deg2"], b["tracking_mse_deg2"]):
            continue
        better, worse = (hi, lo) if b["value"] > a["value"] else (lo, hi)
        bt, wt = results[better], results[worse]
        tracks = bt["tracking_mse_deg2"] < wt["tracking_mse_deg2"]
        out.append(f"Paper: within one reward the higher-value setting tracks better (setting {hi} over {lo}). "
                   f"Here the higher value is setting {better} ({bt['value']:.4g} vs {wt['value']:.4g}); it tracks "
                   f"{'better' if tracks else 'worse'} ({bt['tracking_mse_deg2']:.4g} vs {wt['tracking_mse_deg2']:.4g} "
                   f"deg^2){'' if better == hi else '; the order of the values differs from the paper'}.")
    if not out:
        out.append("The paper's relations need settings from both rewards (1-4 and 5-8) or the pairs 2/4, 6/8; "
                   "this report has too few settings to test them.")
    return out


def rankings(results: Mapping[Any, Mapping[str, float]], settings: Mapping[Hashable, Setting]
             ) -> dict[str, dict[str, Any]]:
    """Settings ranked by value (highest first) within each reward function, ours and the paper's."""
    out = {}
    for lab, ns in reward_groups(settings).items():
        here = sorted(ns, key=lambda n: results[n]["value"], reverse=True)
        paper_vals = [settings[n].paper_value for n in ns]
        paper = sorted(ns, key=lambda n: settings[n].paper_value, reverse=True) if None not in paper_vals else None
        out[lab] = {"settings": ns, "here": here, "paper": paper,
                    "highest_here": here[0], "lowest_here": here[-1],
                    "highest_paper": paper[0] if paper else None, "lowest_paper": paper[-1] if paper else None,
                    "kendall_tau": kendall_tau([results[n]["value"] for n in ns], paper_vals)
                    if paper else None}
    return out


def gains_text(gains: Sequence[float]) -> str:
    """A gain set as the paper writes it, e.g. ``30, 0.2`` (``[Kp, Kd]``) or ``24, 2.4, 24`` (``[Kp, Ki, Kd]``)."""
    return ", ".join(f"{x:g}" for x in gains)


# --------------------------------------------------------------------------------------------
# The reproduction's result: tables.json and tables.md
# --------------------------------------------------------------------------------------------
def _number_text(x: float | None, fmt: str = ".4g") -> str:
    return "-" if x is None else format(x, fmt)


@dataclass
class TablesResult:
    """The reproduction: per-setting results, relations, rankings and how they were obtained."""

    results: dict[int, dict[str, Any]]
    settings: dict[int, Setting]
    subject_source: str
    config: PPOConfig
    quick: bool
    seed: int
    episodes: int
    wall_time_s: float
    processes: int
    notes: list[str] = field(default_factory=list)

    @property
    def relations(self) -> list[Relation]:
        return relations(self.results, self.settings)

    @property
    def rankings(self) -> dict[str, dict[str, Any]]:
        return rankings(self.results, self.settings)

    def to_dict(self) -> dict[str, Any]:
        return {"schema": "dammrl.tables/1", "quick": self.quick, "subject_source": self.subject_source,
                "seed": self.seed, "episodes": self.episodes, "steps_per_setting": self.config.num_updates *
                self.config.batch_size, "config": self.config.to_dict(), "processes": self.processes,
                "wall_time_s": self.wall_time_s,
                "settings": {str(n): r for n, r in sorted(self.results.items())},
                "paper_table3": {str(n): {"human_action_mse": a, "tracking_mse_deg2": b, "value": c}
                                 for n, (a, b, c) in paper_table3(self.settings).items()},
                "relations": [r.to_dict() for r in self.relations],
                "rankings": self.rankings, "notes": self.notes}

    def _table2_lines(self) -> list[str]:
        g = _number_text

        def pd(gs):
            return gains_text((gs.kp, gs.kd))

        def pid(gs):
            return gains_text((gs.kp, gs.ki, gs.kd))

        lines = ["## Table 2: settings and values", "",
                 "| setting | reward | human PD 1 | human PD 2 | machine PID 1 | machine PID 2 | value (paper) "
                 "| value (here) | best fixed pair (here) | V(s0) human / machine critic | discounted return, "
                 "sampled actions |",
                 "|---|---|---|---|---|---|---|---|---|---|---|"]
        for n in sorted(self.results):
            s, r = self.settings[n], self.results[n]
            hp, mp = s.human_pd, s.machine_pid
            v0 = r.get("critic_value_s0", {})
            lines.append(f"| {n} | {s.reward.label()} | {pd(hp[0])} | {pd(hp[1]) if len(hp) > 1 else '-'} | "
                         f"{pid(mp[0])} | {pid(mp[1]) if len(mp) > 1 else '-'} | {g(s.paper_value, '.2f')} | "
                         f"{g(r['value'], '.5g')} | {g(r.get('best_fixed_value'), '.5g')} | "
                         f"{g(v0.get('human'), '.4g')} / {g(v0.get('machine'), '.4g')} | "
                         f"{g(r.get('discounted_return_sampled'), '.4g')} |")
        lines += ["", "Value: mean episode return of the trained pair's most probable actions (as deployed). Best "
                  "fixed pair: the best of the 10 constant (indicator, PID) pairs on the same kind of episodes. "
                  f"V(s0) is each critic's estimate of the discounted return (gamma {self.config.gamma:g}) of the "
                  "sampling policy it was trained with; the last column is that return measured.", ""]
        return lines

    def _table3_lines(self) -> list[str]:
        g = _number_text
        paper = paper_table3(self.settings)
        lines = ["## Table 3: human action and tracking error (paper: subject 1, settings "
                 f"{', '.join(map(str, paper))})", "",
                 "| setting | human action MSE [N^2] paper | here | tracking error MSE [deg^2] paper | here "
                 "| value paper | here |", "|---|---|---|---|---|---|---|"]
        for n in sorted(self.results):
            r, pp = self.results[n], paper.get(n)
            lines.append(f"| {n} | {g(pp[0] if pp else None, '.2f')} | {g(r['human_action_mse'])} | "
                         f"{g(pp[1] if pp else None, '.2f')} | {g(r['tracking_mse_deg2'])} | "
                         f"{g(pp[2] if pp else None, '.2f')} | {g(r['value'], '.5g')} |")
        return lines

    def _relation_lines(self) -> list[str]:
        lines = ["", "## The paper's relations: do they hold here?", ""]
        for rel in self.relations:
            paper = "n/a" if rel.paper is None else ("holds" if rel.paper else "does not hold")
            lines.append(f"- **{'holds' if rel.here else 'does not hold'} here** (paper: {paper}): {rel.claim}; "
                         f"{rel.detail}")
        lines += ["", "## Ranking by value within each reward function", ""]
        for lab, rk in self.rankings.items():
            lines.append(f"- {lab}: here {' > '.join(map(str, rk['here']))}"
                         + (f"; paper {' > '.join(map(str, rk['paper']))} (Kendall tau {rk['kendall_tau']:+.2f})"
                            if rk["paper"] else "")
                         + f"; lowest/highest here {rk['lowest_here']}/{rk['highest_here']}"
                         + (f", paper {rk['lowest_paper']}/{rk['highest_paper']}" if rk["paper"] else ""))
        return lines

    def to_markdown(self) -> str:
        lines = ["# The paper's Tables 2 and 3, reproduced in simulation", ""]
        lines += [f"Subject model: {self.subject_source}. Training: {self.config.num_updates} PPO updates x "
                  f"{self.config.batch_size} decisions = {self.config.num_updates * self.config.batch_size} "
                  f"environment steps per setting, seed {self.seed}"
                  f"{' (--quick)' if self.quick else ''}; evaluation: {self.episodes} episodes per setting, greedy "
                  f"policies. Wall-clock time: {self.wall_time_s:.0f} s ({self.processes} process"
                  f"{'es' if self.processes > 1 else ''}).", ""]
        lines += ["Values here are mean episode returns of eq. (5) with the SPEC's signs "
                  "(-mu r_m - kappa r_c + rho r_e, summed over the 30 s episode), so they are negative; the "
                  "paper's are positive with offsets and units it does not give. Compare orderings, not digits.", ""]
        lines += self._table2_lines() + self._table3_lines() + self._relation_lines()
        lines += ["", "The paper tested settings 2 and 4 (effort-weighted) and 6 and 8 (comfort-weighted) as the "
                  "lowest- and highest-valued of each reward; by its own Table 2 the lowest comfort-weighted "
                  "setting is 7 (460.14), not 6 (908.92). Setting 7's machine gains in Table 2 equal setting 4's "
                  "although the text calls it similar to setting 3; the table's numbers are used.", ""]
        if self.notes:
            lines += ["## Notes", ""] + [f"- {n}" for n in self.notes] + [""]
        return "\n".join(lines)

    def save(self, out_dir: str | Path) -> dict[str, Path]:
        out_dir = Path(out_dir)
        return {"json": write_json_atomic(out_dir / "tables.json", self.to_dict()),
                "md": write_text_atomic(out_dir / "tables.md", self.to_markdown())}


__all__ = ["PAPER_TABLE3_MSE", "Table3Row", "Relation", "TablesResult", "paper_setting", "table3_row", "as_setting",
           "setting_order", "reward_groups", "effort_and_comfort", "paper_tested_pairs", "paper_table3", "kendall_tau",
           "relations", "relation_sentences", "rankings", "gains_text"]

"""The paper's Tables 2 and 3 and the relations it draws from them (SPEC section 6), defined once.

``workbench reproduce`` writes a :class:`TablesResult` (``tables.json``, ``tables.md``: the
:func:`relations` and :func:`rankings` below); the report's Tables 2/3 section
(:func:`workbench.report_sections.tables_section`) shows :func:`table3_row` beside its rows and
states :func:`relation_sentences`. Both use the same groups, pairs and paper numbers (defined in
:mod:`rl.paper_settings`, exported here too):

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
* Settings of the two rewards with the same human PD and machine PID banks are bank-matched pairs
  (:func:`bank_matched_pairs`: 1/5, 2/6, 3/8, 4/7), the comparison of the rewards that no bank confounds.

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

from rl.paper_settings import (PAPER_TABLE3_MSE, Table3Row, as_setting, bank_matched_pairs, effort_and_comfort,
                               paper_setting, paper_table3, paper_tested_pairs, reward_groups, setting_order,
                               table3_row)
from submodels.io import write_json_atomic, write_text_atomic
from submodels.settings import Setting

if TYPE_CHECKING:  # rl.ppo imports torch; the report imports this module without it
    from rl.ppo import PPOConfig

#: The compared quantities: (name in claims, key in results, unit).
_QUANTITIES = (("human action MSE", "human_action_mse", "N^2"), ("tracking error MSE", "tracking_mse_deg2", "deg^2"))


# --------------------------------------------------------------------------------------------
# Statistics over seeds (pure: unit-tested on hand-made seed tables)
# --------------------------------------------------------------------------------------------
#: How a relation is decided from its per-seed differences ``d_s`` (claimed direction: ``d > 0``).
#: One seed: its sign. ``"seeds"`` (the default): it holds when every seed has ``d_s > 0`` and is
#: reversed when every seed has ``d_s < 0``, else "mixed". ``"interval"``: it holds when the 95 %
#: Student-t interval of the mean ``d`` lies above 0, is reversed when it lies below, else
#: "undecided". Seeds are paired by their index (seed ``s`` of every setting saw the same
#: evaluation episodes), so ``d_s`` is computed within a seed.
RULES: dict[str, str] = {
    "seeds": "holds when the difference has the claimed sign in every seed (reversed: the other sign in every "
             "seed; otherwise mixed)",
    "interval": "holds when the 95 % Student-t interval of the mean seed-paired difference excludes 0 on the "
                "claimed side (reversed: on the other side; otherwise undecided)",
}


@dataclass(frozen=True)
class Estimate:
    """A quantity over seeds: its mean, 95 % Student-t interval (None with one seed) and the values."""

    mean: float
    low: float | None
    high: float | None
    values: tuple[float, ...]

    @classmethod
    def of(cls, values: Sequence[float]) -> "Estimate":
        """The mean and 95 % interval ``mean +- t(0.975, n-1) sd / sqrt(n)`` of ``values`` (n >= 1, finite)."""
        v = tuple(float(x) for x in values)
        if not v or not all(math.isfinite(x) for x in v):
            raise ValueError(f"an estimate needs finite values, got {v}")
        m = sum(v) / len(v)
        if len(v) < 2:
            return cls(m, None, None, v)
        from scipy.stats import t as student_t

        sd = math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1))
        half = float(student_t.ppf(0.975, len(v) - 1)) * sd / math.sqrt(len(v))
        return cls(m, m - half, m + half, v)

    def text(self, fmt: str = ".4g") -> str:
        """``12.3 [10.1, 14.5]`` (or the mean alone for one seed)."""
        if self.low is None:
            return format(self.mean, fmt)
        return f"{self.mean:{fmt}} [{self.low:{fmt}}, {self.high:{fmt}}]"

    def to_dict(self) -> dict[str, Any]:
        return {"mean": self.mean, "ci95": None if self.low is None else [self.low, self.high],
                "values": list(self.values)}


def decide(diffs: Sequence[float], rule: str = "seeds") -> str:
    """The verdict of a relation from its per-seed differences (see :data:`RULES`).

    Returns ``"holds"``, ``"reversed"``, or ``"mixed"`` (rule ``seeds``) / ``"undecided"`` (rule
    ``interval``); a difference of exactly 0 in a seed supports neither direction.
    """
    if rule not in RULES:
        raise ValueError(f"unknown rule {rule!r} (known: {sorted(RULES)})")
    d = [float(x) for x in diffs]
    if len(d) == 1 or rule == "seeds":
        if all(x > 0 for x in d):
            return "holds"
        if all(x < 0 for x in d):
            return "reversed"
        return "mixed"
    est = Estimate.of(d)
    if est.low > 0:
        return "holds"
    if est.high < 0:
        return "reversed"
    return "undecided"


def seed_tables(results: Mapping[Any, Any]) -> list[dict[Any, Mapping[str, Any]]]:
    """Per-setting results as one table per seed: ``[{setting: result of seed i}, ...]``.

    ``results[k]`` is one result mapping (a single seed) or a sequence of them, one per seed in the
    same seed order for every setting.
    """
    per = {k: ([r] if isinstance(r, Mapping) else list(r)) for k, r in results.items()}
    counts = {len(v) for v in per.values()}
    if len(counts) > 1:
        raise ValueError(f"every setting needs the same number of seeds, got {sorted(counts)}")
    n = counts.pop() if counts else 0
    return [{k: v[i] for k, v in per.items()} for i in range(n)]


def summarise(results: Mapping[Any, Any], quantities: Sequence[str]) -> dict[Any, dict[str, Estimate]]:
    """Per setting, an :class:`Estimate` over seeds of each of ``quantities`` present and not None in every seed."""
    tables = seed_tables(results)
    out: dict[Any, dict[str, Estimate]] = {}
    for k in results:
        est = {}
        for q in quantities:
            vals = [t[k].get(q) for t in tables]
            if vals and all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals):
                est[q] = Estimate.of(vals)
        out[k] = est
    return out


# --------------------------------------------------------------------------------------------
# Relations and rankings (pure: unit-tested on hand-made numbers)
# --------------------------------------------------------------------------------------------
@dataclass
class Relation:
    """One relation the paper draws, checked on the paper's numbers and on ours (over seeds).

    ``verdict`` is the decision by ``rule`` (:data:`RULES`); ``here`` is ``verdict == "holds"``.
    ``effect`` is the claimed difference ``d`` (positive when the relation holds) over seeds, in
    ``unit``; ``seeds_agree`` counts the seeds with ``d > 0``.
    """

    claim: str
    paper: bool | None
    here: bool
    detail: str
    verdict: str = ""
    effect: Estimate | None = None
    seeds_agree: int = 0
    n_seeds: int = 1
    unit: str = ""
    rule: str = "seeds"

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["effect"] = None if self.effect is None else self.effect.to_dict()
        return d


class _Claim(NamedTuple):
    """A relation to decide: ``difference(table) > 0`` where it holds, on a table of one seed (or the paper's)."""

    claim: str
    difference: Any          # Callable[[Mapping[key, Mapping[str, float]]], float]
    keys: tuple[Any, ...]    # the settings it compares (for the detail)
    quantity: str
    unit: str
    on_paper: bool           # the paper's own numbers can decide it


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


def _group_claims(groups: tuple[list[Any], list[Any]], pairs: list[tuple[Any, Any]]) -> list[_Claim]:
    """Per quantity: the tested settings of the effort-weighted reward above those of the comfort-weighted one,
    and the effort-weighted group's mean above the comfort-weighted group's."""
    effort, comfort = groups
    (e_lo, e_hi), (c_lo, c_hi) = pairs
    out = []
    for name, q, unit in _QUANTITIES:
        out.append(_Claim(
            f"{name}: settings {e_lo} and {e_hi} (effort-weighted) above {c_lo} and {c_hi} (comfort-weighted)",
            lambda t, q=q: min(t[e_lo][q], t[e_hi][q]) - max(t[c_lo][q], t[c_hi][q]),
            (e_lo, e_hi, c_lo, c_hi), q, unit, True))
        out.append(_Claim(
            f"{name}: mean over settings {_span(effort)} above mean over {_span(comfort)}",
            lambda t, q=q: _mean(t, effort, q) - _mean(t, comfort, q), tuple(effort) + tuple(comfort), q, unit,
            False))
    return out


def _claims(settings: Mapping[Hashable, Setting], mean_value: Mapping[Any, float]) -> list[_Claim]:
    """Every relation the paper draws that ``settings`` can test (SPEC section 6), plus the within-reward
    check of our own ranking; ``mean_value`` (mean over seeds) picks each reward's best and worst here."""
    groups, pairs = effort_and_comfort(settings), paper_tested_pairs(settings)
    out = _group_claims(groups, pairs) if groups and len(pairs) == 2 else []
    matched = bank_matched_pairs(settings)
    if matched:     # the paper's direction between the rewards, where the banks are the same
        names = ", ".join(f"{e}/{c}" for e, c in matched)
        for name, q, unit in _QUANTITIES:
            out.append(_Claim(
                f"{name}: effort-weighted above comfort-weighted in every pair with the same controller banks "
                f"({names})", lambda t, q=q: min(t[e][q] - t[c][q] for e, c in matched),
                tuple(k for pair in matched for k in pair), q, unit, False))
    for lo, hi in pairs:
        out.append(_Claim(f"setting {hi} (higher paper value) tracks better than setting {lo}",
                          lambda t, lo=lo, hi=hi: t[lo]["tracking_mse_deg2"] - t[hi]["tracking_mse_deg2"],
                          (hi, lo), "tracking_mse_deg2", "deg^2", True))
        out.append(_Claim(f"setting {hi} has a higher value than setting {lo}",
                          lambda t, lo=lo, hi=hi: t[hi]["value"] - t[lo]["value"], (hi, lo), "value", "", True))
    for lab, keys in reward_groups(settings).items():
        best, worst = max(keys, key=mean_value.get), min(keys, key=mean_value.get)
        out.append(_Claim(
            f"within {lab}: the highest-valued setting here ({best}) tracks better than the lowest-valued ({worst})",
            lambda t, b=best, w=worst: t[w]["tracking_mse_deg2"] - t[b]["tracking_mse_deg2"], (best, worst),
            "tracking_mse_deg2", "deg^2", False))
    return out


def _decided(c: _Claim, tables: list[dict[Any, Mapping[str, Any]]], summary: Mapping[Any, Mapping[str, Estimate]],
             paper: Mapping[Any, Mapping[str, float]], rule: str) -> Relation:
    diffs = [float(c.difference(t)) for t in tables]
    verdict, effect = decide(diffs, rule), Estimate.of(diffs)
    on_paper = c.on_paper and all(k in paper for k in c.keys)
    unit = f" [{c.unit}]" if c.unit else ""
    fmt = ".6g" if c.quantity == "value" else ".4g"
    here = ", ".join(f"{k}: {summary[k][c.quantity].text(fmt)}" for k in c.keys)
    agree = sum(d > 0 for d in diffs)
    detail = (f"here {here}{unit}; difference {effect.text(fmt)}{unit}, {agree} of {len(diffs)} seed"
              f"{'s' * (len(diffs) > 1)} in the claimed direction")
    if not c.on_paper:
        detail += f" (paper: only {', '.join(map(str, paper))} reported)"
    return Relation(c.claim, (c.difference(paper) > 0) if on_paper else None, verdict == "holds", detail,
                    verdict=verdict, effect=effect, seeds_agree=agree, n_seeds=len(diffs), unit=c.unit, rule=rule)


def relations(results: Mapping[Any, Any], settings: Mapping[Hashable, Setting], *,
              rule: str = "seeds") -> list[Relation]:
    """The paper's relations (SPEC section 6), each on the paper's numbers and on ``results``, decided over seeds.

    Parameters
    ----------
    results : mapping setting key -> result or sequence of results (one per seed)
        Each result has ``value``, ``human_action_mse``, ``tracking_mse_deg2``, for every key of
        ``settings``. The relations between the rewards need both rewards' Table 3 settings; the
        within-reward ones are drawn for each reward function present.
    settings : mapping setting key -> Setting
    rule : str
        How seeds decide a relation (:data:`RULES`).
    """
    tables = seed_tables(results)
    summary = summarise(results, [q for _, q, _ in _QUANTITIES] + ["value"])
    paper = {k: {"human_action_mse": r.human_action_mse, "tracking_mse_deg2": r.tracking_mse_deg2, "value": r.value}
             for k, r in paper_table3(settings).items()}
    mean_value = {k: e["value"].mean for k, e in summary.items()}
    return [_decided(c, tables, summary, paper, rule) for c in _claims(settings, mean_value)]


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


def rankings(results: Mapping[Any, Any], settings: Mapping[Hashable, Setting]) -> dict[str, dict[str, Any]]:
    """Settings ranked by mean value over seeds (highest first) within each reward function, ours and the paper's.

    With several seeds each neighbouring pair of the ranking says whether every seed orders it
    the same way (``resolved``), the ranking is written ``4 > 3 ~ 1 > 2`` (``~``: the seeds
    disagree), and Kendall's tau against the paper's order is given per seed beside the one of
    the means.
    """
    tables = seed_tables(results)
    mean = {k: e["value"].mean for k, e in summarise(results, ["value"]).items()}
    out = {}
    for lab, ns in reward_groups(settings).items():
        here = sorted(ns, key=lambda n: mean[n], reverse=True)
        resolved = [all(t[a]["value"] > t[b]["value"] for t in tables) for a, b in zip(here, here[1:])]
        text = str(here[0]) + "".join(f" {'>' if ok else '~'} {b}" for ok, b in zip(resolved, here[1:]))
        paper_vals = [settings[n].paper_value for n in ns]
        paper = sorted(ns, key=lambda n: settings[n].paper_value, reverse=True) if None not in paper_vals else None
        out[lab] = {"settings": ns, "here": here, "here_text": text, "resolved": resolved, "paper": paper,
                    "highest_here": here[0], "lowest_here": here[-1],
                    "highest_paper": paper[0] if paper else None, "lowest_paper": paper[-1] if paper else None,
                    "kendall_tau": kendall_tau([mean[n] for n in ns], paper_vals) if paper else None,
                    "kendall_tau_seeds": [kendall_tau([t[n]["value"] for n in ns], paper_vals) for t in tables]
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


#: Per-setting quantities summarised over seeds (mean and 95 % interval) in ``tables.json``.
SUMMARISED = ("value", "value_std", "human_action_mse", "tracking_mse_deg2", "discounted_return",
              "critic_v0_human", "critic_v0_machine", "value_sampled", "discounted_return_sampled", "random_value",
              "best_fixed_value", "reward_tracking_sum", "reward_comfort_sum", "reward_effort_sum",
              "indicator_changes_per_s", "followed_fraction", "rest_fraction", "train_wall_time_s")


@dataclass
class TablesResult:
    """The reproduction: per-setting results of every seed, relations, rankings and how they were obtained.

    Attributes
    ----------
    results : dict
        Setting number -> one result per seed (in the order of ``seeds``; a single mapping is one
        seed). A result has at least ``value``, ``human_action_mse``, ``tracking_mse_deg2``.
    seeds : list of int
        The training seeds.
    rule : str
        How seeds decide a relation (:data:`RULES`).
    """

    results: dict[int, Any]
    settings: dict[int, Setting]
    subject_source: str
    config: PPOConfig
    quick: bool
    seeds: list[int]
    episodes: int
    wall_time_s: float
    processes: int
    notes: list[str] = field(default_factory=list)
    rule: str = "seeds"
    env_config: dict[str, Any] = field(default_factory=dict)
    figures: dict[str, str] = field(default_factory=dict)

    @property
    def per_seed(self) -> dict[int, list[dict[str, Any]]]:
        return {n: ([r] if isinstance(r, Mapping) else list(r)) for n, r in self.results.items()}

    @functools.cached_property
    def summary(self) -> dict[int, dict[str, Estimate]]:
        return summarise(self.results, SUMMARISED)

    @property
    def relations(self) -> list[Relation]:
        return relations(self.results, self.settings, rule=self.rule)

    @property
    def rankings(self) -> dict[str, dict[str, Any]]:
        return rankings(self.results, self.settings)

    def setting_dict(self, n: int) -> dict[str, Any]:
        """``tables.json``'s entry of setting ``n``: the means, their 95 % intervals and every seed's result."""
        est, s = self.summary[n], self.settings[n]
        out: dict[str, Any] = {"setting": n, "reward": s.reward.label(), "paper_value": s.paper_value}
        out.update({q: e.mean for q, e in est.items()})
        out["ci95"] = {q: [e.low, e.high] for q, e in est.items() if e.low is not None}
        out["per_seed"] = {str(seed): r for seed, r in zip(self.seeds, self.per_seed[n])}
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"schema": "dammrl.tables/1", "quick": self.quick, "subject_source": self.subject_source,
                "seeds": list(self.seeds), "rule": self.rule, "rule_text": RULES[self.rule],
                "episodes": self.episodes, "steps_per_setting": self.config.num_updates * self.config.batch_size,
                "config": self.config.to_dict(), "env_config": self.env_config, "processes": self.processes,
                "wall_time_s": self.wall_time_s,
                "settings": {str(n): self.setting_dict(n) for n in sorted(self.results)},
                "paper_table3": {str(n): {"human_action_mse": a, "tracking_mse_deg2": b, "value": c}
                                 for n, (a, b, c) in paper_table3(self.settings).items()},
                "relations": [r.to_dict() for r in self.relations],
                "rankings": self.rankings, "figures": self.figures, "notes": self.notes}

    def _text(self, n: int, q: str, fmt: str = ".4g") -> str:
        e = self.summary[n].get(q)
        return "-" if e is None else e.text(fmt)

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
            s = self.settings[n]
            hp, mp = s.human_pd, s.machine_pid
            lines.append(f"| {n} | {s.reward.label()} | {pd(hp[0])} | {pd(hp[1]) if len(hp) > 1 else '-'} | "
                         f"{pid(mp[0])} | {pid(mp[1]) if len(mp) > 1 else '-'} | {g(s.paper_value, '.2f')} | "
                         f"{self._text(n, 'value', '.5g')} | {self._text(n, 'best_fixed_value', '.5g')} | "
                         f"{self._text(n, 'critic_v0_human')} / {self._text(n, 'critic_v0_machine')} | "
                         f"{self._text(n, 'discounted_return_sampled')} |")
        lines += ["", "Value: mean episode return of the trained pair's most probable actions (as deployed). Best "
                  "fixed pair: the best of the 10 constant (indicator, PID) pairs on the same kind of episodes. "
                  f"V(s0) is each critic's estimate of the discounted return (gamma {self.config.gamma:g}) of the "
                  "sampling policy it was trained with; the last column is that return measured. "
                  f"{self._over_seeds()}", ""]
        return lines

    def _over_seeds(self) -> str:
        n = len(self.seeds)
        return ("One seed." if n == 1 else
                f"Each entry: mean over {n} seeds [95 % Student-t interval]; the seeds' values are in tables.json.")

    def _table3_lines(self) -> list[str]:
        g = _number_text
        paper = paper_table3(self.settings)
        lines = ["## Table 3: human action and tracking error (paper: subject 1, settings "
                 f"{', '.join(map(str, paper))})", "",
                 "| setting | human action MSE [N^2] paper | here | tracking error MSE [deg^2] paper | here "
                 "| value paper | here |", "|---|---|---|---|---|---|---|"]
        for n in sorted(self.results):
            pp = paper.get(n)
            lines.append(f"| {n} | {g(pp[0] if pp else None, '.2f')} | {self._text(n, 'human_action_mse')} | "
                         f"{g(pp[1] if pp else None, '.2f')} | {self._text(n, 'tracking_mse_deg2')} | "
                         f"{g(pp[2] if pp else None, '.2f')} | {self._text(n, 'value', '.5g')} |")
        return lines

    def _why_lines(self) -> list[str]:
        paper = paper_table3(self.settings)
        lines = ["", "## Why each policy does what it does", "",
                 "Per setting, means over seeds of the evaluation episodes: the three reward terms of eq. (5) summed "
                 "over the episode, weighted as in the reward (they add up to the value, less any trip penalty); "
                 "how often the indicator changes; the share of its changes after which the new level stayed on "
                 "show at least the subject's response time (a person could follow it); the share of the "
                 "session shown the rest indicator (0: no participation asked); and the two MSEs, paper beside "
                 "ours.", "",
                 "| setting | reward | -mu sum r_m | -kappa sum r_c | +rho sum r_e | indicator changes [1/s] "
                 "| followed [%] | at rest [%] | human action MSE [N^2] here (paper) "
                 "| tracking MSE [deg^2] here (paper) |", "|---|---|---|---|---|---|---|---|---|---|"]
        for n in sorted(self.results):
            w, est, pp = self.settings[n].reward, self.summary[n], paper.get(n)

            def scaled(q, factor, fmt=".4g"):
                e = est.get(q)
                return "-" if e is None else format(factor * e.mean, fmt)
            lines.append(
                f"| {n} | {w.label()} | {scaled('reward_tracking_sum', -w.tracking)} | "
                f"{scaled('reward_comfort_sum', -w.comfort)} | {scaled('reward_effort_sum', w.effort)} | "
                f"{scaled('indicator_changes_per_s', 1, '.3g')} | {scaled('followed_fraction', 100, '.0f')} | "
                f"{scaled('rest_fraction', 100, '.0f')} | {self._text(n, 'human_action_mse')} "
                f"({_number_text(pp[0] if pp else None, '.2f')}) | {self._text(n, 'tracking_mse_deg2')} "
                f"({_number_text(pp[1] if pp else None, '.2f')}) |")
        lines += [""] + [f"![{lab}]({path})" for lab, path in self.figures.items()]
        return lines

    def _relation_lines(self) -> list[str]:
        lines = ["", "## The paper's relations: do they hold here?", "",
                 f"Rule ({len(self.seeds)} seed{'s' * (len(self.seeds) > 1)}): a relation {RULES[self.rule]}.", ""]
        for rel in self.relations:
            paper = "n/a" if rel.paper is None else ("holds" if rel.paper else "does not hold")
            lines.append(f"- **{rel.verdict} here** (paper: {paper}): {rel.claim}; {rel.detail}")
        lines += ["", "## Ranking by value within each reward function", "",
                  "`~` joins neighbours whose order the seeds do not agree on.", ""]
        for lab, rk in self.rankings.items():
            taus = rk.get("kendall_tau_seeds") or []
            seeds_tau = (f", per seed {', '.join(f'{t:+.2f}' for t in taus)}" if len(taus) > 1 else "")
            lines.append(f"- {lab}: here {rk['here_text']}"
                         + (f"; paper {' > '.join(map(str, rk['paper']))} (Kendall tau {rk['kendall_tau']:+.2f}"
                            f"{seeds_tau})" if rk["paper"] else "")
                         + f"; lowest/highest here {rk['lowest_here']}/{rk['highest_here']}"
                         + (f", paper {rk['lowest_paper']}/{rk['highest_paper']}" if rk["paper"] else ""))
        return lines

    def to_markdown(self) -> str:
        lines = ["# The paper's Tables 2 and 3, reproduced in simulation", ""]
        seeds = ", ".join(map(str, self.seeds))
        lines += [f"Subject model: {self.subject_source}. Training: {self.config.num_updates} PPO updates x "
                  f"{self.config.batch_size} decisions = {self.config.num_updates * self.config.batch_size} "
                  f"environment steps per setting and seed, seed{'s' * (len(self.seeds) > 1)} {seeds}"
                  f"{' (--quick)' if self.quick else ''}; evaluation: {self.episodes} episodes per setting, greedy "
                  f"policies. Wall-clock time: {self.wall_time_s:.0f} s ({self.processes} process"
                  f"{'es' if self.processes > 1 else ''}).", ""]
        if self.env_config:
            hold = self.env_config.get("human_min_hold_s")
            lines += [f"Virtual human: minimum indicator hold {_number_text(hold, '.3g')} s; positions in the "
                      f"rewards in {self.env_config.get('reward_position_unit', 'deg')}; reward window k = "
                      f"{self.env_config.get('reward_window')}.", ""]
        lines += ["Values here are mean episode returns of eq. (5) with the SPEC's signs "
                  "(-mu r_m - kappa r_c + rho r_e, summed over the 30 s episode), so they are negative; the "
                  "paper's are positive with offsets and units it does not give. Compare orderings, not digits.", ""]
        lines += self._table2_lines() + self._table3_lines() + self._why_lines() + self._relation_lines()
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


__all__ = ["PAPER_TABLE3_MSE", "Table3Row", "RULES", "SUMMARISED", "Estimate", "decide", "seed_tables", "summarise",
           "Relation", "TablesResult", "paper_setting", "table3_row", "as_setting",
           "setting_order", "reward_groups", "effort_and_comfort", "paper_tested_pairs", "bank_matched_pairs",
           "paper_table3", "kendall_tau",
           "relations", "relation_sentences", "rankings", "gains_text"]

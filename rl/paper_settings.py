"""Which of a study's settings are the paper's, and how the paper groups and pairs them (SPEC section 6).

A setting is one of the paper's by what it is, not by its number or label: its reward weights and both
controller banks equal those of a setting of the bundled ``submodels/data/paper_settings.json``
(:func:`paper_setting`). The paper's settings present are grouped by their reward weights
(:func:`reward_groups`, :func:`effort_and_comfort`); within each group the two settings of the paper's Table 3
form the tested pair (:func:`paper_tested_pairs`), and settings of the two rewards with the same banks are
bank-matched pairs (:func:`bank_matched_pairs`). :mod:`rl.tables` draws the paper's relations from them.
"""

from __future__ import annotations

import functools
from typing import Any, Hashable, Mapping, NamedTuple

from submodels.settings import Setting, load_settings


#: The paper's Table 3 ("Comparison of MSE values of subject 1 for selected settings",
#: ``tab:comparison_mse``; SPEC section 6): human action MSE and tracking error MSE of the settings
#: it tested, by their number in the bundled paper settings file. The paper gives no units (ours:
#: N^2 and deg^2). The value column is each setting's ``paper_value``.
PAPER_TABLE3_MSE: dict[int, tuple[float, float]] = {
    2: (502.25, 308.80), 4: (468.17, 4.57), 6: (419.35, 2.29), 8: (460.84, 1.46)}


class Table3Row(NamedTuple):
    """One row of the paper's Table 3 (subject 1)."""

    human_action_mse: float
    tracking_mse_deg2: float
    value: float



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


def bank_matched_pairs(settings: Mapping[Hashable, Setting]) -> list[tuple[Any, Any]]:
    """(effort-weighted, comfort-weighted) settings with the same human PD and machine PID banks, in setting order.

    The fair comparison of the two rewards: the banks set how much pressure a level asks for and how
    hard the machine drives, so only a pair that shares both isolates the reward (1/5, 2/6, 3/8, 4/7
    in the paper's numbering; from the settings data, under any numbering).
    """
    groups = effort_and_comfort(settings)
    if groups is None:
        return []
    effort, comfort = groups
    pairs = []
    for e in effort:
        banks = (settings[e].human_pd, settings[e].machine_pid)
        pairs += [(e, c) for c in comfort if (settings[c].human_pd, settings[c].machine_pid) == banks]
    return pairs


def paper_table3(settings: Mapping[Hashable, Setting]) -> dict[Any, Table3Row]:
    """The paper's Table 3 rows of ``settings``, by their keys, in setting order."""
    rows = {k: table3_row(settings[k]) for k in sorted(settings, key=setting_order)}
    return {k: r for k, r in rows.items() if r is not None}


__all__ = ["PAPER_TABLE3_MSE", "Table3Row", "paper_setting", "table3_row", "as_setting", "setting_order",
           "reward_groups", "effort_and_comfort", "paper_tested_pairs", "bank_matched_pairs", "paper_table3"]

"""The paper's eight settings (Table 2) and user settings files in the same format.

A settings file is JSON::

    {"schema": "dammrl.settings/1",
     "settings": [{"number": 1,
                   "reward": {"tracking": 1, "comfort": 1, "effort": 5},
                   "human_pd": [[30, 0.2], [15, 0.1]],
                   "machine_pid": [[24, 2.4, 24], [12, 1.2, 12]],
                   "paper_value": 2124.89, "note": "..."}, ...]}

``reward`` holds the weights ``mu`` (tracking, eq. 2), ``kappa`` (comfort, eq. 3) and
``rho`` (effort, eq. 4) of eq. (5); the environment applies ``-mu``, ``-kappa``, ``+rho``
(SPEC section 2). Human PD gains are ``[Kp, Kd]`` on ``dp / dp_max`` [N m, N m s];
machine PID gains are ``[Kp, Ki, Kd]`` on the angle error [N m/rad, N m/(rad s), N m s/rad].
The bundled file is ``submodels/data/paper_settings.json``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

from submodels.controllers import PIDGains
from submodels.errors import ConfigError, InputError
from submodels.io import is_finite_number, read_json, require_schema

SCHEMA = "dammrl.settings/1"
#: Schema of a designed controller bank (``CONTROLLERS.json``, written by ``workbench design``).
CONTROLLERS_SCHEMA = "dammrl.controller-bank/1"

#: The two agents of every setting, in the order of each (human, machine) pair: the human agent
#: (virtual patient) picks the indicator, the machine agent a PID of the machine bank.
AGENTS: tuple[str, str] = ("human", "machine")
#: The visual indicator levels ``v`` shown to the subject (press heel hard, heel, rest, toes, press
#: toes hard); the human agent's action ``i`` shows ``INDICATOR_LEVELS[i]``.
INDICATOR_LEVELS: tuple[int, ...] = (-2, -1, 0, 1, 2)
#: Number of indicator levels (the human agent's actions).
N_INDICATOR_LEVELS = len(INDICATOR_LEVELS)


@dataclass(frozen=True)
class RewardWeights:
    """Weights of eq. (5) ``r = -mu r_m - kappa r_c + rho r_e`` and of the optional eq. (1) terms.

    Attributes
    ----------
    tracking : float
        mu, weight of the tracking penalty r_m (eq. 2) [1/deg^2].
    comfort : float
        kappa, weight of the comfort (jerk) penalty r_c (eq. 3) [1/deg].
    effort : float
        rho, weight of the effort reward r_e (eq. 4) [1/indicator^2].
    speed : float
        beta, weight of the machine speed term of eq. (1) [s/deg]; 0 disables it (paper's eq. 5 setting).
    """

    tracking: float = 1.0
    comfort: float = 1.0
    effort: float = 1.0
    speed: float = 0.0

    def __post_init__(self) -> None:
        for name in ("tracking", "comfort", "effort", "speed"):
            v = getattr(self, name)
            if not is_finite_number(v) or v < 0:
                raise ConfigError(f"reward weight must be a finite number >= 0, got {v!r}", column=f"reward.{name}")

    def label(self) -> str:
        """The paper's notation, e.g. ``r_m + r_c + 5 r_e``."""
        def term(w: float, sym: str) -> str:
            return sym if w == 1 else f"{w:g} {sym}"
        parts = [term(w, s) for w, s in ((self.tracking, "r_m"), (self.comfort, "r_c"), (self.effort, "r_e")) if w]
        if self.speed:
            parts.append(term(self.speed, "omega"))
        return " + ".join(parts)


@dataclass(frozen=True)
class Setting:
    """One training setting: reward weights and the two sub-controller banks.

    Attributes
    ----------
    number : int
        Setting number (1-8 for the paper's Table 2).
    reward : RewardWeights
    human_pd : tuple of PIDGains
        Human PD bank, most intense first (PD 1 is used for ``|v| = 2``).
    machine_pid : tuple of PIDGains
        Machine PID bank; the machine agent's action indexes it.
    paper_value : float or None
        The paper's reported value, for side-by-side reports only.
    note : str
    """

    number: int
    reward: RewardWeights
    human_pd: tuple[PIDGains, ...]
    machine_pid: tuple[PIDGains, ...]
    paper_value: float | None = None
    note: str = ""

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, where: str | None = None) -> "Setting":
        """Validate and build a setting; errors name ``where`` (file) and the field."""
        def fail(msg: str, fld: str):
            raise ConfigError(msg, path=where, column=fld)

        if not isinstance(data, Mapping):
            fail(f"each setting must be an object, got {type(data).__name__}", "settings[]")
        number = data.get("number")
        if isinstance(number, bool) or not isinstance(number, int):
            fail(f"'number' must be an integer, got {number!r}", "number")
        prefix = f"settings[{number}]"
        known = {"number", "reward", "human_pd", "machine_pid", "paper_value", "note"}
        for key in data:
            if key not in known:
                fail(f"unknown field (expected one of {sorted(known)})", f"{prefix}.{key}")
        try:
            reward = RewardWeights(**dict(data.get("reward", {})))
        except TypeError as exc:
            fail(f"bad reward weights: {exc}", f"{prefix}.reward")
        except ConfigError as exc:
            fail(exc.reason, f"{prefix}.{exc.column}")
        banks = {}
        for name in ("human_pd", "machine_pid"):
            raw = data.get(name)
            if not isinstance(raw, list) or not raw:
                fail("must be a non-empty list of gain sets", f"{prefix}.{name}")
            try:
                banks[name] = tuple(PIDGains.from_any(g, field=f"{prefix}.{name}[{i}]") for i, g in enumerate(raw))
            except ConfigError as exc:
                fail(exc.reason, exc.column)
        value = data.get("paper_value")
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
            fail(f"must be a number or null, got {value!r}", f"{prefix}.paper_value")
        return cls(number=number, reward=reward, human_pd=banks["human_pd"], machine_pid=banks["machine_pid"],
                   paper_value=None if value is None else float(value), note=str(data.get("note", "")))

    def to_dict(self) -> dict[str, Any]:
        return {
            "number": self.number,
            "reward": {"tracking": self.reward.tracking, "comfort": self.reward.comfort,
                       "effort": self.reward.effort, "speed": self.reward.speed},
            "human_pd": [[g.kp, g.kd] for g in self.human_pd],
            "machine_pid": [[g.kp, g.ki, g.kd] for g in self.machine_pid],
            "paper_value": self.paper_value,
            "note": self.note,
        }


def load_settings(path: str | Path | None = None) -> dict[int, Setting]:
    """Load every setting of a settings file (default: the paper's Table 2), keyed by number."""

    if path is None:
        ref = resources.files("submodels") / "data" / "paper_settings.json"
        where = "paper_settings.json"
        data = json.loads(ref.read_text(encoding="utf-8"))
    else:
        where = str(path)
        data = read_json(path)
    require_schema(data, SCHEMA, "a settings file", where)
    items = data.get("settings")
    if not isinstance(items, list) or not items:
        raise InputError("'settings' must be a non-empty list", path=where, column="settings")
    out: dict[int, Setting] = {}
    for item in items:
        s = Setting.from_dict(item, where=where)
        if s.number in out:
            raise InputError(f"setting number {s.number} appears twice", path=where, column="number")
        out[s.number] = s
    return out


def load_setting(number: int, path: str | Path | None = None) -> Setting:
    """Load one setting by number from ``path`` (default: the paper's Table 2)."""
    settings = load_settings(path)
    if number not in settings:
        raise InputError(f"no setting number {number} (available: {sorted(settings)})",
                         path=path or "paper_settings.json", column="number")
    return settings[number]


# ---------------------------------------------------------------------------------------
# CONTROLLERS.json (a designed controller bank) -> Setting
# ---------------------------------------------------------------------------------------
def load_controller_bank(path: str | Path) -> Setting:
    """Read a designed controller bank (``CONTROLLERS.json``, schema ``dammrl.controller-bank/1``;
    formerly written as ``BANK.json``) as a :class:`Setting`.

    The machine bank is ``machine_pid[*].gains``, the human bank ``human_pd[*].gains`` (most
    intense first); reward weights come from the optional ``reward`` field, else the defaults;
    the setting number from the optional ``number`` field, else 0.

    Raises
    ------
    InputError
        Naming the file and the field for a wrong schema, a missing bank or bad gains.
    """
    where = str(path)
    data = read_json(path)
    require_schema(data, CONTROLLERS_SCHEMA, "a controller bank", where)
    banks: dict[str, tuple[PIDGains, ...]] = {}
    for name in ("machine_pid", "human_pd"):
        items = data.get(name)
        if not isinstance(items, list) or not items:
            raise InputError("must be a non-empty list of controllers", path=where, column=name)
        gains = []
        for i, item in enumerate(items):
            if not isinstance(item, Mapping) or "gains" not in item:
                raise InputError("each controller needs a 'gains' object", path=where, column=f"{name}[{i}]")
            try:
                gains.append(PIDGains.from_any(item["gains"], field=f"{name}[{i}].gains"))
            except ConfigError as exc:
                raise InputError(exc.reason, path=where, column=exc.column) from None
        banks[name] = tuple(gains)
    reward = RewardWeights()
    if data.get("reward") is not None:
        raw = data["reward"]
        if not isinstance(raw, Mapping):
            raise InputError("must be an object of reward weights", path=where, column="reward")
        try:
            reward = RewardWeights(**dict(raw))
        except TypeError as exc:
            raise InputError(f"bad reward weights: {exc}", path=where, column="reward") from None
        except ConfigError as exc:
            raise InputError(exc.reason, path=where, column=exc.column) from None
    number = data.get("number", 0)
    if isinstance(number, bool) or not isinstance(number, int):
        raise InputError(f"must be an integer, got {number!r}", path=where, column="number")
    return Setting(number=number, reward=reward, human_pd=banks["human_pd"], machine_pid=banks["machine_pid"],
                   note=f"controller bank {where} (subject {data.get('subject', '?')})")

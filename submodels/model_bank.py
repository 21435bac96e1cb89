"""Reading a model bank file (``MODELBANK.json``, schema ``dammrl.model-bank/1``).

:mod:`identification.bank` builds and writes banks; this reader sits in the bottom layer because
training (:func:`rl.training.train` with ``model_bank``) and the study read them too.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from submodels.errors import InputError
from submodels.io import is_finite_number, read_json, require_schema
from submodels.subject import SubjectModel

BANK_SCHEMA = "dammrl.model-bank/1"
#: the axes a bank is clustered on (:func:`identification.bank.features`) and its members' spread is given on
FEATURES = ("ln_gain_n", "delay_s", "ln_rise_time_63_s")


def load_model_bank(path: str | Path) -> tuple[tuple[SubjectModel, ...], np.ndarray]:
    """Read ``MODELBANK.json``: the representative models and their weights (sum 1).

    Raises
    ------
    InputError
        Naming the file and the field: wrong schema, no entries, a bad weight, spread or model.
    """
    models, weights, _ = read_model_bank(path)
    return models, weights


def read_model_bank(path: str | Path) -> tuple[tuple[SubjectModel, ...], np.ndarray, np.ndarray]:
    """:func:`load_model_bank` and each entry's ``spread`` on :data:`FEATURES`, shape (K, 3) (0 where absent)."""
    where = str(path)
    data = read_json(path)
    require_schema(data, BANK_SCHEMA, "a model bank", where)
    entries = data.get("entries")
    if not isinstance(entries, list) or not entries:
        raise InputError("'entries' must be a non-empty list", path=where, column="entries")
    models, weights, spreads = [], [], []
    for i, e in enumerate(entries):
        if not isinstance(e, dict):
            raise InputError("entry must be an object", path=where, column=f"entries[{i}]")
        w = e.get("weight")
        if not is_finite_number(w) or w <= 0:
            raise InputError(f"weight must be a number > 0, got {w!r}", path=where, column=f"entries[{i}].weight")
        try:
            models.append(SubjectModel.from_dict(e.get("model"), where=where))
        except InputError as exc:
            raise InputError(exc.reason, path=where, column=f"entries[{i}].model.{exc.column or ''}".rstrip(".")) \
                from None
        weights.append(float(w))
        spread = e.get("spread", {})
        if not isinstance(spread, dict):
            raise InputError("spread must be an object", path=where, column=f"entries[{i}].spread")
        for key in spread:
            if key not in FEATURES:
                raise InputError(f"unknown feature (expected {', '.join(FEATURES)})", path=where,
                                 column=f"entries[{i}].spread.{key}")
        row = [spread.get(k, 0.0) for k in FEATURES]
        for k, v in zip(FEATURES, row):
            if not is_finite_number(v) or v < 0:
                raise InputError(f"must be a number >= 0, got {v!r}", path=where, column=f"entries[{i}].spread.{k}")
        spreads.append(row)
    weights = np.array(weights)
    if abs(weights.sum() - 1.0) > 1e-6:
        raise InputError(f"weights must sum to 1, they sum to {weights.sum():.6g}", path=where, column="entries")
    return tuple(models), weights, np.array(spreads, dtype=float)


#: How a model bank's members share the training episodes (:func:`member_shares`).
MEMBER_WEIGHTS = ("cluster", "uniform")


def check_member_weights(rule: str, column: str = "member_weights") -> str:
    """``rule`` if it is one of :data:`MEMBER_WEIGHTS`, else an InputError naming ``column``."""
    if rule not in MEMBER_WEIGHTS:
        raise InputError(f"unknown member weighting {rule!r} (expected one of {list(MEMBER_WEIGHTS)})",
                         column=column)
    return rule


def member_shares(weights: np.ndarray, rule: str) -> np.ndarray:
    """Each bank member's share of the training episodes under ``rule`` (:data:`MEMBER_WEIGHTS`).

    ``"cluster"``: the bank's weights (each representative's share of the subjects it was
    clustered from); ``"uniform"``: one share each, so a representative of few subjects (often
    the extreme ones) is trained on as often as the common one.
    """
    check_member_weights(rule)
    w = np.asarray(weights, dtype=float)
    return w / w.sum() if rule == "cluster" else np.full(w.shape, 1.0 / w.size)


def perturbed_population(models: Sequence[SubjectModel], weights: Sequence[float], spreads: np.ndarray,
                         per_member: int, seed: int = 0) -> tuple[tuple[SubjectModel, ...], np.ndarray]:
    """Each bank member and ``per_member`` perturbations of it within its spread, sharing its weight.

    A perturbation draws ``d ~ N(0, diag(spread^2))`` on :data:`FEATURES` and applies it to the
    member's biofeedback sub-model (:meth:`~submodels.biofeedback.FOPDT.perturbed`): gain times
    ``exp(d_0)``, dead time plus ``d_1`` (at least 0), lag times ``exp(d_2)``; the plant and noise
    stay the member's. A member of spread 0 (a cluster of one) gets no copies. The ``1 +
    per_member`` models of a member share its weight equally.

    Parameters
    ----------
    models, weights, spreads
        The bank (:func:`read_model_bank`).
    per_member : int
        Perturbed copies per member (0: the bank as it is).
    seed : int
        Seeds the draws.

    Returns
    -------
    models : tuple of SubjectModel
        Members first, in the bank's order, then the copies (named ``MEMBER~J``).
    weights : ndarray
        Summing to 1.
    """
    if per_member < 0:
        raise InputError(f"perturbations per member must be >= 0, got {per_member}", column="perturb")
    rng = np.random.default_rng(seed)
    spreads = np.asarray(spreads, dtype=float).reshape(len(models), len(FEATURES))
    out, out_w, copies = list(models), [], []
    counts = [per_member if np.any(sp > 0) else 0 for sp in spreads]
    for m, w, sp, k in zip(models, weights, spreads, counts):
        out_w.append(float(w) / (1 + k))
        for j in range(k):
            d = rng.normal(0.0, sp)
            bio = m.biofeedback.perturbed(math.exp(d[0]), float(d[1]), math.exp(d[2]))
            copies.append((dataclasses.replace(m, biofeedback=bio, subject=f"{m.subject}~{j + 1}"), float(w) / (1 + k)))
    out += [c[0] for c in copies]
    w = np.array(out_w + [c[1] for c in copies])
    return tuple(out), w / w.sum()


__all__ = ["BANK_SCHEMA", "FEATURES", "MEMBER_WEIGHTS", "load_model_bank", "read_model_bank", "member_shares",
           "check_member_weights", "perturbed_population"]

"""Reading a model bank file (``MODELBANK.json``, schema ``dammrl.model-bank/1``).

:mod:`identification.bank` builds and writes banks; this reader sits in the bottom layer because
training (:func:`rl.train.train` with ``model_bank``) and the study read them too.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from submodels.errors import InputError
from submodels.io import read_json, require_schema
from submodels.subject import SubjectModel

BANK_SCHEMA = "dammrl.model-bank/1"


def load_model_bank(path: str | Path) -> tuple[tuple[SubjectModel, ...], np.ndarray]:
    """Read ``MODELBANK.json``: the representative models and their weights (sum 1).

    Raises
    ------
    InputError
        Naming the file and the field: wrong schema, no entries, a bad weight or model.
    """
    where = str(path)
    data = read_json(path)
    require_schema(data, BANK_SCHEMA, "a model bank", where)
    entries = data.get("entries")
    if not isinstance(entries, list) or not entries:
        raise InputError("'entries' must be a non-empty list", path=where, column="entries")
    models, weights = [], []
    for i, e in enumerate(entries):
        if not isinstance(e, dict):
            raise InputError("entry must be an object", path=where, column=f"entries[{i}]")
        w = e.get("weight")
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w <= 0:
            raise InputError(f"weight must be a number > 0, got {w!r}", path=where, column=f"entries[{i}].weight")
        try:
            models.append(SubjectModel.from_dict(e.get("model"), where=where))
        except InputError as exc:
            raise InputError(exc.reason, path=where, column=f"entries[{i}].model.{exc.column or ''}".rstrip(".")) \
                from None
        weights.append(float(w))
    weights = np.array(weights)
    if abs(weights.sum() - 1.0) > 1e-6:
        raise InputError(f"weights must sum to 1, they sum to {weights.sum():.6g}", path=where, column="entries")
    return tuple(models), weights


__all__ = ["BANK_SCHEMA", "load_model_bank"]

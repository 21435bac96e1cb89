"""Banks of representative biofeedback sub-models (the paper's "levels of incapacity").

:func:`build_bank` clusters identified subject models (one per subject or per session) by their
biofeedback response and keeps one representative per cluster, weighted by the cluster's share:

* features: ``ln gain_n``, ``delay_s`` and ``ln t63_s`` (the 63 % rise time of the lag, which puts
  FOPDT and SOPDT responses on one axis), each z-scored across the models;
* k-means with k-means++ seeding (:func:`scipy.cluster.vq.kmeans2`), ``n_init`` seeded restarts,
  the lowest within-cluster sum of squares kept;
* representative: the member nearest to its cluster centre (a real identified model, so its
  structure and plant stay consistent); weight: cluster size / number of models.

Entries are ordered by gain, strongest first. File schema ``dammrl.model-bank/1``::

    {"schema": "dammrl.model-bank/1", "clusters": K, "seed": 0, "method": "...",
     "features": ["ln_gain_n", "delay_s", "ln_rise_time_63_s"],
     "normalisation": {"mean": [...], "std": [...]},
     "entries": [{"weight": 0.4, "representative": "subject01", "members": ["subject01", ...],
                  "centroid": [...], "spread": {"ln_gain_n": ..., "delay_s": ..., "ln_rise_time_63_s": ...},
                  "model": {a dammrl.submodels/1 model}}, ...]}

``spread``: the members' standard deviation on each feature (absent in older files: read as 0).

:func:`submodels.model_bank.load_model_bank` (re-exported here) returns ``(models, weights)`` for the
environment, which draws its simulated subject from the bank at each reset (``workbench train
--model-bank``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import scipy.cluster.vq

from submodels.biofeedback import BiofeedbackModel
from submodels.errors import InputError
from submodels.io import write_json_atomic
from submodels.model_bank import BANK_SCHEMA, FEATURES, load_model_bank, read_model_bank  # noqa: F401 (re-exported)
from submodels.subject import SubjectModel



def rise_time_63_s(model: BiofeedbackModel, dt_s: float = 1e-3, horizon_s: float = 5.0) -> float:
    """Time for the delay-free unit-step response to reach 63.2 % of its final value [s]."""
    lag = type(model)(**{**{k: v for k, v in model.to_dict()["params"].items()}, "delay_s": 0.0})
    n = int(horizon_s / dt_s)
    y = lag.simulate(np.ones(n), dt_s) / lag.gain_n
    above = np.flatnonzero(y >= 1 - math.exp(-1))
    return float(above[0] * dt_s) if above.size else horizon_s


def features(model: SubjectModel) -> np.ndarray:
    """``[ln |gain_n|, delay_s, ln t63_s]`` of a subject model's biofeedback sub-model."""
    bio = model.biofeedback
    return np.array([math.log(abs(bio.gain_n)), bio.delay_s, math.log(rise_time_63_s(bio))])


@dataclass
class ModelBank:
    """A weighted bank of representative subject models (see the module docstring).

    Attributes
    ----------
    models : tuple of SubjectModel
        Representatives, strongest gain first.
    weights : ndarray
        Cluster shares (sum 1).
    members : list of list of str
        Labels of the models in each cluster.
    representatives : list of str
    centroids : ndarray, shape (K, 3)
        Cluster centres in normalised feature space.
    mean, std : ndarray
        Feature normalisation.
    seed : int
    inertia : float
        Within-cluster sum of squares (normalised features).
    spreads : ndarray, shape (K, 3)
        Standard deviation of each cluster's members on each feature, in the features' own units
        (``ln`` gain, delay [s], ``ln`` t63); 0 for a cluster of one. Training over the bank may
        perturb each representative within it (:func:`submodels.model_bank.perturbed_population`).
    """

    models: tuple[SubjectModel, ...]
    weights: np.ndarray
    members: list[list[str]]
    representatives: list[str]
    centroids: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    seed: int
    inertia: float
    n_init: int = 10
    sources: list[str] = field(default_factory=list)
    spreads: np.ndarray | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": BANK_SCHEMA,
            "clusters": len(self.models),
            "seed": self.seed,
            "method": f"k-means (k-means++ seeding, {self.n_init} seeded restarts) on z-scored features; "
                      "representative = member nearest to the centre; weight = cluster share",
            "features": list(FEATURES),
            "normalisation": {"mean": self.mean.tolist(), "std": self.std.tolist()},
            "inertia": self.inertia,
            "sources": list(self.sources),
            "entries": [{"weight": float(w), "representative": rep, "members": list(mem), "centroid": c.tolist(),
                         "spread": dict(zip(FEATURES, map(float, sp))), "model": m.to_dict()}
                        for m, w, mem, rep, c, sp in zip(self.models, self.weights, self.members,
                                                         self.representatives, self.centroids, self._spreads())],
        }

    def _spreads(self) -> np.ndarray:
        return np.zeros((len(self.models), len(FEATURES))) if self.spreads is None else np.asarray(self.spreads)

    def save(self, path: str | Path) -> Path:
        """Write ``MODELBANK.json`` atomically."""
        return write_json_atomic(path, self.to_dict())

    def figure(self, all_models: Sequence[SubjectModel] | None = None, labels: Sequence[str] | None = None):
        """Scatter of gain vs delay (marker size: rise time), representatives highlighted."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        fig = Figure(figsize=(6, 4.5), layout="constrained")
        FigureCanvasAgg(fig)
        ax = fig.subplots()
        if all_models is not None:
            f = np.array([features(m) for m in all_models])
            ax.scatter(f[:, 1], np.exp(f[:, 0]), s=40 * np.exp(f[:, 2]) / 0.1, color="0.7", label="models")
            for lab, x, y in zip(labels or [], f[:, 1], np.exp(f[:, 0])):
                ax.annotate(lab, (x, y), fontsize=6)
        r = np.array([features(m) for m in self.models])
        ax.scatter(r[:, 1], np.exp(r[:, 0]), s=40 * np.exp(r[:, 2]) / 0.1, color="C3", marker="*",
                   label="representatives")
        for w, x, y in zip(self.weights, r[:, 1], np.exp(r[:, 0])):
            ax.annotate(f"{w:.2f}", (x, y), color="C3", fontsize=8, xytext=(4, 4), textcoords="offset points")
        ax.set_xlabel("delay [s]")
        ax.set_ylabel("gain [N per indicator unit]")
        ax.legend(fontsize=7)
        return fig


def build_bank(models: Sequence[SubjectModel], clusters: int, *, seed: int = 0, n_init: int = 10,
               labels: Sequence[str] | None = None, sources: Sequence[str] | None = None) -> ModelBank:
    """Cluster subject models into ``clusters`` representatives (see the module docstring).

    Raises
    ------
    InputError
        Fewer models than clusters, or ``clusters < 1``.
    """
    n = len(models)
    if clusters < 1:
        raise InputError(f"--clusters must be >= 1, got {clusters}", column="clusters")
    if n < clusters:
        raise InputError(f"{n} model(s) cannot form {clusters} clusters (need at least as many models)",
                         column="clusters")
    labels = list(labels) if labels is not None else [m.subject for m in models]
    feats = np.array([features(m) for m in models])
    mean = feats.mean(axis=0)
    std = feats.std(axis=0)
    std[std < 1e-12] = 1.0
    z = (feats - mean) / std
    rng = np.random.default_rng(seed)
    best = None
    if clusters == n:
        best = (0.0, z.copy(), np.arange(n))
    else:
        for _ in range(n_init):
            centres, assign = scipy.cluster.vq.kmeans2(z, clusters, minit="++", rng=rng, missing="raise")
            inertia = float(np.sum((z - centres[assign]) ** 2))
            if len(np.unique(assign)) == clusters and (best is None or inertia < best[0] - 1e-12):
                best = (inertia, centres, assign)
    if best is None:  # pragma: no cover - only with many identical models
        raise InputError(f"k-means found fewer than {clusters} distinct clusters (identical models?)",
                         column="clusters")
    inertia, centres, assign = best
    entries = []
    for c in range(clusters):
        idx = np.flatnonzero(assign == c)
        rep = idx[np.argmin(np.sum((z[idx] - centres[c]) ** 2, axis=1))]
        entries.append((feats[rep, 0], rep, idx, centres[c], feats[idx].std(axis=0)))
    entries.sort(key=lambda e: -e[0])
    return ModelBank(models=tuple(models[e[1]] for e in entries),
                     weights=np.array([e[2].size / n for e in entries]),
                     members=[[labels[i] for i in e[2]] for e in entries],
                     representatives=[labels[e[1]] for e in entries],
                     centroids=np.array([e[3] for e in entries]), mean=mean, std=std, seed=seed,
                     inertia=inertia, n_init=n_init, sources=list(sources or []),
                     spreads=np.array([e[4] for e in entries]))

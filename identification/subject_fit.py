"""Procedure Step 0 for one subject: recordings -> biofeedback and plant sub-models -> ``MODEL.json``.

:func:`identify` loads and segments the recordings, fits every biofeedback structure jointly over
all biofeedback segments (FOPDT and SOPDT by default), chooses one with
:func:`identification.biofeedback_fit.select_structure`, fits the plant jointly over all plant
segments when there are any, estimates the noise levels from the residuals and returns an
:class:`IdentificationResult`, which writes the ``dammrl.submodels/1`` file (through
:class:`submodels.subject.SubjectModel`) and plots measured against simulated signals.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from identification.biofeedback_fit import (
    STRUCTURES,
    BiofeedbackEstimator,
    BiofeedbackExperiment,
    BiofeedbackFit,
    select_structure,
)
from identification.lab_formats import ColumnMap, read_recordings
from identification.plant_fit import PlantEstimator, PlantExperiment, PlantFit
from identification.recording import (
    Recording,
    Segment,
    SegmentationOptions,
    check_segment,
    find_segments,
)
from submodels.errors import InputError
from submodels.io import atomic_path, write_json_atomic
from submodels.plant import PedalParams
from submodels.subject import SensorNoise, SubjectModel

#: Fields of a candidate entry in ``MODEL.json`` (the rest of a fit stays in ``biofeedback``).
_CANDIDATE_KEYS = ("structure", "params", "std", "fit_percent", "fit_percent_estimation", "aic", "whiteness")


@dataclass
class IdentificationOptions:
    """Settings of :func:`identify`.

    Attributes
    ----------
    structures : tuple of str
        Biofeedback structures to try.
    validation_fraction : float
        Held-out tail of every experiment.
    min_fit_gain_percent : float
        Validation-fit margin a more complex structure needs (with a lower AIC) to be chosen.
    max_delay_s : float
        Largest biofeedback delay searched [s].
    subject_torque : bool
        Include the measured subject torque in the plant input.
    plant_terms : tuple of str
        Nonlinear plant terms to fit as well: some of ``"coulomb"``, ``"gravity"``
        (see :mod:`identification.plant_fit`).
    segmentation : SegmentationOptions
    """

    structures: tuple[str, ...] = ("fopdt", "sopdt")
    validation_fraction: float = 0.3
    min_fit_gain_percent: float = 0.2
    max_delay_s: float = 0.6
    subject_torque: bool = True
    plant_terms: tuple[str, ...] = ()
    segmentation: SegmentationOptions = field(default_factory=SegmentationOptions)


@dataclass
class Trace:
    """Measured and simulated signal of one experiment, for plots (not serialised)."""

    kind: str
    label: str
    time_s: np.ndarray
    measured: np.ndarray
    simulated: dict[str, np.ndarray]
    split_time_s: float
    indicator: np.ndarray | None = None
    unit: str = ""


@dataclass
class IdentificationResult:
    """Everything :func:`identify` found for one subject.

    Attributes
    ----------
    subject : str
    biofeedback : BiofeedbackFit
        The chosen structure.
    candidates : list of BiofeedbackFit
        Every structure tried (the chosen one included).
    plant : PlantFit or None
        None when no recording excites the plant.
    noise : SensorNoise
        Noise levels estimated from the residuals (approximate; see :func:`estimate_noise`).
    calibration : dict
        ``max_pressure_difference_n``, ``lever_arm_m``.
    recordings : list of dict
        Source files, sample times and segments found.
    selection : dict
        The structure-selection rule and its inputs.
    timing_s : dict
        Wall-clock time of each stage [s].
    traces : list of Trace
        Signals for :meth:`plot` (not written to JSON).
    """

    subject: str
    biofeedback: BiofeedbackFit
    candidates: list[BiofeedbackFit]
    plant: PlantFit | None
    noise: SensorNoise
    calibration: dict[str, float]
    recordings: list[dict[str, Any]]
    selection: dict[str, Any]
    timing_s: dict[str, float]
    traces: list[Trace] = field(default_factory=list, repr=False)

    def to_subject_model(self, base_plant: PedalParams | None = None) -> SubjectModel:
        """The subject model the simulation and the RL environment load."""
        bio_info = self.biofeedback.to_dict()
        bio_info.pop("structure")
        bio_info.pop("params")
        fit_info: dict[str, Any] = {
            "biofeedback": bio_info,
            "candidates": [{k: c.to_dict()[k] for k in _CANDIDATE_KEYS} for c in self.candidates],
            "identification": {"recordings": self.recordings, "selection": self.selection,
                               "timing_s": self.timing_s, "software": "dammrl-workbench identification"},
        }
        plant = base_plant or PedalParams()
        if self.plant is not None:
            pinfo = self.plant.to_dict()
            pinfo.pop("params")
            fit_info["plant"] = pinfo
            plant = self.plant.pedal(plant)
        return SubjectModel(subject=self.subject, biofeedback=self.biofeedback.model(), plant=plant,
                            max_pressure_difference_n=self.calibration["max_pressure_difference_n"],
                            lever_arm_m=self.calibration["lever_arm_m"], noise=self.noise, fit_info=fit_info)

    def to_dict(self) -> dict[str, Any]:
        """The ``dammrl.submodels/1`` mapping (``plant`` only when it was identified)."""
        data = self.to_subject_model().to_dict()
        if self.plant is None:
            data.pop("plant", None)
        else:
            # Only the identified parameters: stops and limits belong to the pedal, not the fit.
            data["plant"]["params"] = dict(self.plant.params)
        return data

    def save(self, path: str | Path) -> Path:
        """Write ``MODEL.json`` atomically."""
        return write_json_atomic(path, self.to_dict())

    def figure(self):
        """A matplotlib ``Figure`` of measured vs simulated signals (no global backend state)."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        n = max(len(self.traces), 1)
        fig = Figure(figsize=(11, 2.8 * n), layout="constrained")
        FigureCanvasAgg(fig)
        axes = fig.subplots(n, 1, squeeze=False)[:, 0]
        for ax, tr in zip(axes, self.traces):
            ax.plot(tr.time_s, tr.measured, color="0.55", lw=0.8, label="measured")
            for (name, y), color in zip(tr.simulated.items(), ("C0", "C3", "C2")):
                ax.plot(tr.time_s, y, color=color, lw=1.1, label=name)
            ax.axvspan(tr.split_time_s, tr.time_s[-1], color="C1", alpha=0.08, label="validation")
            if tr.indicator is not None:
                ax2 = ax.twinx()
                ax2.step(tr.time_s, tr.indicator, where="post", color="C2", lw=0.8, alpha=0.6)
                ax2.set_ylabel("indicator v")
                ax2.set_ylim(-2.6, 2.6)
            ax.set_ylabel(tr.unit)
            ax.set_title(tr.label, fontsize=9)
            ax.legend(loc="upper left", fontsize=7, ncol=4)
        axes[-1].set_xlabel("time [s]")
        fig.suptitle(f"{self.subject}: biofeedback {self.biofeedback.structure} "
                     f"(fit {self.biofeedback.fit_percent:.1f} %)"
                     + (f", plant fit {self.plant.fit_percent:.1f} %" if self.plant is not None else ""))
        return fig

    def plot(self, path: str | Path) -> Path:
        """Render :meth:`figure` to a PNG atomically and return the path."""
        path = Path(path)
        fig = self.figure()
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=90)
        return path


def estimate_noise(bio: BiofeedbackFit, plant: PlantFit | None, counts_per_rev: int | None) -> SensorNoise:
    """Noise levels for :class:`SensorNoise` from the fit residuals (approximate).

    * force variability (``human_noise_n``, its time constant): the AR(1) part of the biofeedback residual;
    * ``pressure_noise_n``: the white part divided by sqrt(2) (``dp`` is the difference of two sensors);
    * ``pressure_drift_n_per_s``: RMS of the estimated ``dp`` drift rates divided by sqrt(2);
    * ``encoder_noise_rad``: the white part of the plant residual less the quantisation
      (``q^2 / 12``); the default when the plant was not identified.
    """
    default = SensorNoise()
    counts = int(counts_per_rev) if counts_per_rev else default.encoder_counts_per_rev
    nz = bio.noise
    tau = nz.get("time_constant_s")
    tau = tau if tau is not None and math.isfinite(tau) and tau > 0 else default.human_noise_time_constant_s
    drift = math.sqrt(float(np.mean([n["drift_n_per_s"] ** 2 for n in bio.nuisance]))) / math.sqrt(2)
    enc = default.encoder_noise_rad
    if plant is not None:
        q = 2 * math.pi / counts
        enc = math.sqrt(max(plant.noise["white_std"] ** 2 - q * q / 12, 0.0))
    return SensorNoise(encoder_counts_per_rev=counts, encoder_noise_rad=float(enc),
                       pressure_noise_n=float(nz["white_std"] / math.sqrt(2)),
                       pressure_drift_n_per_s=float(drift), human_noise_n=float(nz["coloured_std"]),
                       human_noise_time_constant_s=float(tau))


def _calibration(recs: Sequence[Recording]) -> tuple[dict[str, float], int | None]:
    cal = {"max_pressure_difference_n": 50.0, "lever_arm_m": 0.1}
    counts = None
    for key in cal:
        values = [(r.path, r.calibration[key]) for r in recs if key in r.calibration]
        if values:
            cal[key] = float(values[0][1])
            for path, v in values[1:]:
                if abs(v - cal[key]) > 1e-9 * max(abs(v), 1.0):
                    raise InputError(f"calibration {key} = {v} differs from {cal[key]} in {values[0][0]}; "
                                     "identify one calibration at a time", path=path, column=f"calibration.{key}")
    for r in recs:
        if "encoder_counts_per_rev" in r.calibration:
            counts = int(r.calibration["encoder_counts_per_rev"])
            break
    return cal, counts


def identify(paths: Sequence[str | Path | Recording], *, subject: str | None = None,
             options: IdentificationOptions | None = None,
             progress: Callable[[str], None] | None = None,
             column_map: ColumnMap | str | Path | None = None) -> IdentificationResult:
    """Identify one subject's sub-models from one or more recordings (fitted jointly).

    Parameters
    ----------
    paths : sequence of path or Recording
        Recording files: CSV (see :mod:`identification.recording`), MATLAB ``.mat`` or XDF
        (:mod:`identification.lab_formats`); or recordings already loaded
        (:meth:`Recording.from_arrays`, :meth:`Recording.from_dataframe`).
    subject : str, optional
        Subject identifier; defaults to the sidecars' ``subject``.
    options : IdentificationOptions, optional
    progress : callable, optional
        Called with one line of text per stage.
    column_map : ColumnMap or path, optional
        Column map (``MAP.toml``) for recordings with foreign column names or units, and for XDF
        (see :mod:`identification.lab_formats`).

    Raises
    ------
    InputError
        Bad recording (file, line, column named), no biofeedback segment, a segment too short.
    """
    opts = options or IdentificationOptions()
    say = progress or (lambda msg: None)
    timing: dict[str, float] = {}
    t0 = time.perf_counter()
    recs = read_recordings(paths, column_map)
    timing["load"] = time.perf_counter() - t0
    subject = _subject_name(recs, subject)
    for r in recs:
        say(f"loaded {r.path}: {r.n_samples} samples at {1 / r.dt_s:.4g} Hz")
    cal, counts = _calibration(recs)
    bio_segs, plant_segs, rec_info = _usable_segments(recs, opts, say)
    t1 = time.perf_counter()
    chosen, candidates, estimators = _fit_biofeedback(bio_segs, opts, say)
    timing["biofeedback"] = time.perf_counter() - t1
    plant_fit = plant_est = None
    if plant_segs:
        t2 = time.perf_counter()
        plant_est = PlantEstimator(validation_fraction=opts.validation_fraction, subject_torque=opts.subject_torque,
                                   terms=opts.plant_terms).fit(plant_segs)
        plant_fit = plant_est.fit_
        timing["plant"] = time.perf_counter() - t2
        say("plant: " + ", ".join(f"{k} = {v:.4g}" for k, v in plant_fit.params.items())
            + f"; validation fit {plant_fit.fit_percent:.1f} %")
    else:
        say("plant: no torque-excitation segment, not identified")
    noise = estimate_noise(chosen, plant_fit, counts)
    timing["total"] = time.perf_counter() - t0
    result = IdentificationResult(
        subject=subject, biofeedback=chosen, candidates=candidates, plant=plant_fit, noise=noise,
        calibration=cal, recordings=rec_info,
        selection={"rule": "simplest structure unless a more complex one has a lower AIC and a validation fit "
                           "higher by at least min_fit_gain_percent",
                   "min_fit_gain_percent": opts.min_fit_gain_percent, "chosen": chosen.structure},
        timing_s=timing)
    result.traces = _traces(estimators, bio_segs, plant_est, plant_segs, opts)
    return result


def _subject_name(recs: Sequence[Recording], subject: str | None) -> str:
    """The given subject, else the one subject the sidecars name."""
    if subject is not None:
        return subject
    names = {r.subject for r in recs if r.subject}
    if len(names) != 1:
        raise InputError("no --subject given and the sidecars name " +
                         (f"several subjects {sorted(names)}" if names else "no subject"),
                         path=recs[0].path, column="subject")
    return names.pop()


def _usable_segments(recs: Sequence[Recording], opts: IdentificationOptions, say: Callable[[str], None]
                     ) -> tuple[list[Segment], list[Segment], list[dict[str, Any]]]:
    """Every recording's segments that pass the segment check, by kind, and a record per recording.

    A segment too short to fit is reported (here and in the model file) and used nowhere; if no
    biofeedback segment is usable, the first such error is raised.
    """
    bio_segs: list[Segment] = []
    plant_segs: list[Segment] = []
    rec_info = []
    rejected: dict[str, list[InputError]] = {"biofeedback": [], "plant": []}
    for r in recs:
        info: dict[str, Any] = {"file": r.path, "samples": r.n_samples, "dt_s": r.dt_s, "subject": r.subject,
                                "segments": [], "skipped_segments": []}
        for s in find_segments(r, opts.segmentation):
            try:
                check_segment(s, opts.segmentation, opts.validation_fraction)
            except InputError as exc:
                rejected[s.kind].append(exc)
                info["skipped_segments"].append(dict(s.describe(), reason=exc.reason))
                say(f"  skipped {s.kind} segment: {exc}")
                continue
            info["segments"].append(s.describe())
            (bio_segs if s.kind == "biofeedback" else plant_segs).append(s)
            say(f"  {s.kind} segment: lines {s.lines[0]}-{s.lines[1]} ({s.duration_s:.1f} s)")
        rec_info.append(info)
    if not bio_segs:
        if rejected["biofeedback"]:
            raise rejected["biofeedback"][0]
        raise InputError("no biofeedback segment found (the indicator never changes); "
                         "the biofeedback sub-model cannot be identified", path=recs[0].path, column="vr_indicator")
    return bio_segs, plant_segs, rec_info


def _fit_biofeedback(bio_segs: Sequence[Segment], opts: IdentificationOptions, say: Callable[[str], None]
                     ) -> tuple[BiofeedbackFit, list[BiofeedbackFit], dict[str, BiofeedbackEstimator]]:
    """Every candidate structure fitted jointly on the segments, and the selected one."""
    candidates: list[BiofeedbackFit] = []
    estimators: dict[str, BiofeedbackEstimator] = {}
    for name in opts.structures:
        est = BiofeedbackEstimator(name, validation_fraction=opts.validation_fraction,
                                   max_delay_s=opts.max_delay_s).fit(bio_segs)
        estimators[name] = est
        candidates.append(est.fit_)
        say(f"biofeedback {name}: " + ", ".join(f"{k} = {v:.4g}" for k, v in est.params_.items())
            + f"; validation fit {est.fit_percent_:.1f} %, AIC {est.aic_:.1f}")
    chosen = select_structure(candidates, opts.min_fit_gain_percent)
    say(f"chosen structure: {chosen.structure}")
    return chosen, candidates, estimators


def _traces(estimators, bio_segs, plant_est, plant_segs, opts) -> list[Trace]:
    traces = []
    for j, seg in enumerate(bio_segs):
        e = BiofeedbackExperiment.from_segment(seg, opts.validation_fraction)
        t = seg.recording.time_s[seg.start:seg.stop]
        sims = {name: est.predict(e, experiment=j) for name, est in estimators.items()}
        traces.append(Trace("biofeedback", f"biofeedback: {seg.recording.path} lines {seg.lines[0]}-{seg.lines[1]}",
                            t, e.dp_n[seg.start:seg.stop], sims, float(seg.recording.time_s[e.split]),
                            indicator=e.indicator[seg.start:seg.stop], unit="dp = front - back [N]"))
    if plant_est is not None:
        label = "J, b, k" + "".join(f" + {t}" for t in plant_est.terms) + " model"
        for j, seg in enumerate(plant_segs):
            e = PlantExperiment.from_segment(seg, opts.validation_fraction, subject_torque=opts.subject_torque)
            y = plant_est.predict(e, j)
            t = seg.recording.time_s[seg.start:seg.stop]
            traces.append(Trace("plant", f"plant: {seg.recording.path} lines {seg.lines[0]}-{seg.lines[1]}", t,
                                np.degrees(e.angle_rad[seg.start:seg.stop]), {label: np.degrees(y)},
                                float(seg.recording.time_s[e.split]), unit="pedal angle [deg]"))
    return traces


__all__ = ["IdentificationOptions", "IdentificationResult", "Trace", "estimate_noise", "identify", "STRUCTURES"]

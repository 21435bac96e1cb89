"""Re-identification of the biofeedback sub-model from a closed-loop session (Procedure Step 3).

A failed session is itself an identification experiment for the biofeedback sub-model: the
indicator the agent showed is the input, the measured pressure difference the output. This
module segments the session log and refits the sub-model with the same estimator and
structure selection as the pre-experiment (:mod:`identification.subject_fit`); the pedal plant and
the sensor noise are kept, since closed-loop torque is no identification experiment for the
plant. :func:`workbench.redesign_loop.redesign` calls it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Sequence

from identification.biofeedback_fit import BiofeedbackEstimator, BiofeedbackExperiment, select_structure
from identification.recording import SegmentationOptions, check_segment, find_segments, load_recording
from submodels.errors import InputError
from submodels.subject import SubjectModel


#: Segmentation of a session for re-identification. A session's indicator may change at every
#: decision (0.1 s), several times more often than the pre-experiment protocol's holds of
#: 0.8-2.5 s, so a shorter span holds as many transitions as a pre-experiment segment: 3 s
#: with 6 indicator changes in the estimation part (the pre-experiment minimum count) is
#: required, not the 10 s of a pre-experiment segment; a session that stopped earlier is
#: refused with the segment check's message. Plant segments are never taken from a session
#: (closed-loop torque is not an identification experiment for the plant).
SESSION_SEGMENTATION = {"min_biofeedback_s": 3.0, "min_indicator_changes": 3, "min_plant_s": 1e9}


def reidentify_biofeedback(session_csv: str | Path, previous_model: Any, *, subject: str | None = None,
                           max_indicator_level: int = 2, validation_fraction: float = 0.3,
                           structures: Sequence[str] = ("fopdt", "sopdt")):
    """Re-fit the biofeedback sub-model on a session's closed-loop data; keep the plant and noise.

    The indicator the agent showed is the input and the measured pressure difference the
    output, as in the pre-experiment. The session's indicator-following segments
    (:func:`identification.recording.find_segments` with :data:`SESSION_SEGMENTATION`, checked
    by :func:`identification.recording.check_segment`) are fitted jointly by
    :class:`identification.biofeedback_fit.BiofeedbackEstimator` for every structure, and
    :func:`identification.biofeedback_fit.select_structure` picks one, as ``identify`` does for a
    pre-experiment. The pedal plant, lever arm and sensor noise stay those of ``previous_model``.

    The calibrated maximum pressure difference ``dp_max`` is raised to the re-identified
    steady response to the most intense cue, ``|K| * max_indicator_level``, when that is larger:
    the hardest cue asks for the subject's hardest press, so a calibration below it is stale
    (it is never lowered).

    Returns
    -------
    (SubjectModel, list of BiofeedbackFit)
        The updated model and every candidate fit (the chosen one first).
    """

    prev = SubjectModel.load(previous_model) if isinstance(previous_model, (str, Path)) else previous_model
    rec = load_recording(session_csv)
    seg_opts = SegmentationOptions(**SESSION_SEGMENTATION)
    segs = [sg for sg in find_segments(rec, seg_opts) if sg.kind == "biofeedback"]
    if not segs:
        raise InputError("no indicator-following segment in the session (the indicator never changes); the "
                         "biofeedback sub-model cannot be re-identified from it", path=session_csv,
                         column="vr_indicator")
    for sg in segs:
        check_segment(sg, seg_opts, validation_fraction)
    exps = [BiofeedbackExperiment.from_segment(sg, validation_fraction) for sg in segs]
    fits = [BiofeedbackEstimator(name, validation_fraction=validation_fraction).fit(exps).fit_
            for name in structures]
    chosen = select_structure(fits)
    bio_info = chosen.to_dict()
    bio_info.pop("structure", None)
    bio_info.pop("params", None)
    info: dict[str, Any] = {"biofeedback": bio_info,
                            "candidates": [{k: f.to_dict().get(k) for k in ("structure", "params", "std",
                                                                             "fit_percent", "aic")} for f in fits]}
    if "plant" in prev.fit_info:
        info["plant"] = dict(prev.fit_info["plant"])
    gain = abs(float(chosen.model().to_dict()["params"]["gain_n"]))
    dp_max = max(prev.max_pressure_difference_n, gain * max_indicator_level)
    info["reidentified_from"] = {"session": str(session_csv), "segments": [sg.describe() for sg in segs],
                                 "segmentation": dict(SESSION_SEGMENTATION),
                                 "previous_biofeedback": prev.biofeedback.to_dict(),
                                 "previous_max_pressure_difference_n": prev.max_pressure_difference_n,
                                 "max_pressure_difference_rule": f"max(previous, |gain| * {max_indicator_level})"}
    model = dataclasses.replace(prev, subject=subject or prev.subject, biofeedback=chosen.model(),
                                max_pressure_difference_n=dp_max, fit_info=info)
    return model, [chosen] + [f for f in fits if f is not chosen]


__all__ = ["SESSION_SEGMENTATION", "reidentify_biofeedback"]

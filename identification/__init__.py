"""Identification (Procedure Step 0 and Step 3): recordings -> biofeedback and pedal sub-models.

* :mod:`identification.recording`: the recording CSV format, validation and segmentation;
* :mod:`identification.biofeedback_fit`: FOPDT/SOPDT fits with the delay estimated (CasADi, IPOPT);
* :mod:`identification.plant_fit`: the pedal plant ``J, b, k`` fit;
* :mod:`identification.subject_fit`: one subject end to end (``workbench identify``);
* :mod:`identification.bank`: banks of representative sub-models (``workbench bank``);
* :mod:`identification.synthetic`: the seeded synthetic study bundled in ``data/``;
* :mod:`identification.baseline`: the same fits with scipy ``least_squares`` (cross-check, benchmark);
* :mod:`identification.reidentify`: the biofeedback sub-model re-identified from a session log (Step 3);
* :mod:`identification.lsq`, :mod:`identification.codegen`, :mod:`identification.statistics`: the
  Gauss-Newton solver over CasADi scans, their compilation to C, and the fit statistics;
* :mod:`identification.design`: controller design (kept apart from the fitting code);
* :mod:`identification.lab_formats`: a lab's own files in: mapped CSV headers and units, MATLAB
  ``.mat``, XDF (LSL); recordings out as ``.mat``;
* :mod:`identification.model_export`: models and banks out for MATLAB/Simulink (``.mat``, JSON).

The notebook API: every name of ``__all__`` is importable from ``identification`` (``from
identification import identify, load_recording, design_bank``), imported from its module on
first use. ``identification.identify`` is the function :func:`identification.subject_fit.identify`, defined in
the module :mod:`identification.subject_fit`.
"""

from submodels.lazy import lazy_exports

_SOURCES = {
    # recordings
    "Recording": "identification.recording", "Segment": "identification.recording",
    "SegmentationOptions": "identification.recording", "load_recording": "identification.recording",
    "load_recordings": "identification.recording", "find_segments": "identification.recording",
    "check_segment": "identification.recording", "sidecar_path": "identification.recording",
    # one subject end to end, and the fits it runs
    "identify": "identification.subject_fit", "IdentificationOptions": "identification.subject_fit",
    "IdentificationResult": "identification.subject_fit", "STRUCTURES": "identification.subject_fit",
    "BiofeedbackEstimator": "identification.biofeedback_fit", "BiofeedbackFit": "identification.biofeedback_fit",
    "select_structure": "identification.biofeedback_fit",
    "PlantEstimator": "identification.plant_fit", "PlantFit": "identification.plant_fit",
    "NonlinearTerms": "identification.plant_fit",
    "fit_percent": "identification.statistics", "aic": "identification.statistics",
    "ljung_box": "identification.statistics",
    # banks of sub-models, re-identification, the synthetic study
    "ModelBank": "identification.bank", "build_bank": "identification.bank", "load_model_bank": "identification.bank",
    "reidentify_biofeedback": "identification.reidentify",
    "SyntheticSubject": "identification.synthetic", "SUBJECTS": "identification.synthetic",
    "subject_by_name": "identification.synthetic", "generate_recording": "identification.synthetic",
    "write_recording": "identification.synthetic",
    # a lab's own formats in and out
    "read_recording": "identification.lab_formats", "read_recordings": "identification.lab_formats",
    "ColumnMap": "identification.lab_formats", "load_column_map": "identification.lab_formats",
    "save_recording": "identification.lab_formats", "export_model": "identification.model_export",
    # controller design (identification.design)
    "design_bank": "identification.design", "DesignSpec": "identification.design",
    "BankDesign": "identification.design", "ExerciseSpec": "identification.design",
}

__all__ = list(_SOURCES)

lazy_exports(__name__, _SOURCES)

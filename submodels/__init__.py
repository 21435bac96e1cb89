"""Sub-models of the DAMMRL system, each declared once and shared by identification,
simulation, the Kalman filter and the RL environment.

* :mod:`submodels.plant`: the pedal plant ``J theta'' + b theta' + k theta = tau``.
* :mod:`submodels.biofeedback`: indicator -> pressure-difference models (FOPDT, SOPDT).
* :mod:`submodels.controllers`: discrete PD/PID sub-controller banks with bumpless switching.
* :mod:`submodels.settings`: the paper's eight settings (Table 2) and user settings files.
* :mod:`submodels.subject`: a subject's identified model file (``dammrl.submodels/1``).
* :mod:`submodels.recording_file`: the one reader of the recording and session formats.
* :mod:`submodels.estimation`: the Kalman filter, RTS smoother and multiple-model estimation.
* :mod:`submodels.errors`, :mod:`submodels.io`: the errors that name the bad input, atomic file output.
* :mod:`submodels.lazy`: the lazily imported exports of this package and the packages above it.

Each name of ``__all__`` is imported from its module on first use, so ``import submodels`` (and
so every ``workbench`` command) pays for neither CasADi nor python-control.
"""

from submodels.lazy import lazy_exports

_SOURCES = {
    "FOPDT": "submodels.biofeedback", "SOPDT": "submodels.biofeedback",
    "BiofeedbackModel": "submodels.biofeedback", "biofeedback_from_dict": "submodels.biofeedback",
    "ControllerBank": "submodels.controllers", "PIDGains": "submodels.controllers",
    "PedalParams": "submodels.plant", "RewardWeights": "submodels.settings",
    "Setting": "submodels.settings", "load_setting": "submodels.settings",
    "load_settings": "submodels.settings", "load_controller_bank": "submodels.settings",
    "SensorNoise": "submodels.subject", "SubjectModel": "submodels.subject", "ModelFile": "submodels.subject",
    "InputError": "submodels.errors", "ConfigError": "submodels.errors",
    "read_table": "submodels.recording_file",
}

__all__ = list(_SOURCES)

lazy_exports(__name__, _SOURCES)

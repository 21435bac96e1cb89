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
* :mod:`submodels.lazy`: the lazily imported exports of the packages above this one.
"""

from submodels.biofeedback import FOPDT, SOPDT, BiofeedbackModel, biofeedback_from_dict
from submodels.controllers import ControllerBank, PIDGains
from submodels.errors import ConfigError, InputError
from submodels.plant import PedalParams
from submodels.recording_file import read_table
from submodels.settings import RewardWeights, Setting, load_controller_bank, load_setting, load_settings
from submodels.subject import SensorNoise, SubjectModel

__all__ = [
    "FOPDT", "SOPDT", "BiofeedbackModel", "biofeedback_from_dict", "ControllerBank", "PIDGains",
    "PedalParams", "RewardWeights", "Setting", "load_setting", "load_settings", "load_controller_bank",
    "SensorNoise", "SubjectModel", "InputError", "ConfigError", "read_table",
]

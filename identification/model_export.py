"""Subject models and model banks out to MATLAB/Simulink (``.mat``) or JSON, with documented names.

``workbench export-model MODEL.json --format mat`` writes the identified sub-models as plain
MATLAB variables, so that ``load MODEL.mat`` gives a Simulink diagram its Transfer Fcn,
Discrete Transfer Fcn and Transport Delay parameters. Every number is a double (scalars 1x1,
vectors rows); text is a char array; SI units throughout (the unit ends each name).

Variables of a subject model (``dammrl.submodels/1``)
-----------------------------------------------------
=====================================  ==================================================================
``export_format``                      ``"dammrl.matlab-model/1"``
``model_schema``                       ``"dammrl.submodels/1"``
``subject``                            the subject's id
``sample_time_s``                      ``T``, the sample time of the discrete forms (default 1e-3 s,
                                       the 1 kHz servo loop the simulator runs the sub-models at)
``bio_structure``                      ``"fopdt"`` or ``"sopdt"``
``bio_num``, ``bio_den``               biofeedback transfer function indicator ``v`` -> ``dp`` [N],
                                       without the delay, coefficients in descending powers of ``s``,
                                       monic denominator: FOPDT ``[0, K/tau]``, ``[1, 1/tau]``;
                                       SOPDT ``[0, 0, K wn^2]``, ``[1, 2 zeta wn, wn^2]``
``bio_delay_s``                        the dead time ``L`` (``tf(bio_num, bio_den, 'InputDelay',
                                       bio_delay_s)``; a Transport Delay block)
``bio_numd``, ``bio_dend``             its exact ZOH discretisation at ``T``, descending powers of ``z``
                                       (same length, ``tf(bio_numd, bio_dend, T)``), delay excluded
``bio_delay_samples``                  ``round(L / T)``, the simulator's whole-sample delay
``bio_gain_n``, ``bio_delay_s``,       the parameters (FOPDT: ``bio_time_constant_s``; SOPDT:
``bio_time_constant_s`` / ...          ``bio_natural_frequency_rad_s``, ``bio_damping_ratio``)
``plant_num``, ``plant_den``           pedal, motor + subject torque [N m] -> angle [rad], the linear
                                       part ``1 / (J s^2 + b s + k)`` as ``[0, 0, 1/J]``,
                                       ``[1, b/J, k/J]``
``plant_numd``, ``plant_dend``         its exact ZOH discretisation at ``T``
``plant_<field>``                      every pedal parameter: ``plant_inertia_kg_m2``,
                                       ``plant_damping_nm_s_per_rad``, ``plant_stiffness_nm_per_rad``,
                                       ``plant_coulomb_friction_nm``, ``plant_gravity_torque_nm``,
                                       ``plant_coulomb_smoothing_rad_s``, ``plant_rom_plantar_rad``,
                                       ``plant_rom_dorsi_rad``, ``plant_torque_limit_nm``
``lever_arm_m``,                       the calibration (subject torque ``lever_arm_m * dp``; the human
``max_pressure_difference_n``          PD's normalisation)
``noise_<field>``                      the sensor noise levels (``noise_encoder_noise_rad``,
                                       ``noise_pressure_noise_n``, ...; see ``SensorNoise``)
=====================================  ==================================================================

The transfer functions are converted (``scipy.signal.ss2tf``) from the state-space forms the
sub-models declare (``submodels.biofeedback``, ``submodels.plant``): the continuous ones from
``state_space()``, the discrete ones from ``discrete(T)``, the exact ZOH the simulator uses; a
coefficient below 1e-12 of the largest of its vector is rounding of the conversion and written as 0.

Variables of a model bank (``dammrl.model-bank/1``)
---------------------------------------------------
``export_format``, ``model_schema`` (``"dammrl.model-bank/1"``), ``sample_time_s``, ``bank_size``
(``K``), ``bank_weights`` (1xK, sum 1), ``bank_representatives`` (1xK cell of the representatives'
labels) and ``bank_models`` (1xK cell of structs, each with the subject-model variables above
except ``export_format``, ``model_schema`` and ``sample_time_s``): ``bank_models{k}.bio_num``.

Variables of a controller bank (``dammrl.controller-bank/1``, ``workbench design``)
----------------------------------------------------------------------------------
For a Simulink servo (Discrete PID Controller blocks, parallel form
``u = Kp e + Ki T/(z - 1) e + Kd N/(1 + N T z/(z - 1)) e``: integrator Forward Euler, filter
Backward Euler, the difference equations of :class:`submodels.controllers.ControllerBank`):

=====================================  ==================================================================
``model_schema``                       ``"dammrl.controller-bank/1"``
``subject``, ``bank_note``             the subject the bank was designed for, and the bank's note
``machine_pid_kp``, ``_ki``, ``_kd``   the machine PID bank, 1xN each [N m/rad, N m/(rad s), N m s/rad],
                                       in the order the machine agent's action indexes it
``human_pd_kp``, ``human_pd_kd``       the human PD bank, 1xM each [N m, N m s] (input ``dp / dp_max``),
                                       most intense first (PD 1 for ``|v| = 2``, PD 2 for ``|v| = 1``)
``pid_derivative_time_constant_s``     ``Tf`` of the derivative filter; ``pid_filter_coefficient_n``
                                       ``= 1 / Tf`` (the block's N)
``pid_filter_pole``, ``_gain``         the filter at ``T``: ``d_k = pole d_k-1 + gain (e_k - e_k-1)``
``pid_bumpless_time_constant_s``       decay of the switching offset (bumpless transfer)
``pid_tracking_time_constant_s``       ``T_t`` of the back-calculation anti-windup
=====================================  ==================================================================

``--format json`` writes the same names and values as one JSON object (cells as lists).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import scipy.io
import scipy.signal

from identification.bank import BANK_SCHEMA, load_model_bank
from submodels.controllers import ControllerBank
from submodels.errors import InputError
from submodels.io import atomic_path, jsonable, read_json, write_json_atomic
from submodels.settings import CONTROLLERS_SCHEMA, load_controller_bank
from submodels.subject import SCHEMA as MODEL_SCHEMA
from submodels.subject import SubjectModel

EXPORT_FORMAT = "dammrl.matlab-model/1"
#: Default sample time of the discrete forms [s]: the simulator's 1 kHz servo loop.
DEFAULT_SAMPLE_TIME_S = 1e-3
FORMATS = ("mat", "json")


def _tf(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator (descending powers) of a single-input single-output state space."""
    num, den = scipy.signal.ss2tf(a, b, c, np.zeros((1, 1)))
    num, den = np.asarray(num, dtype=float).ravel(), np.asarray(den, dtype=float).ravel()
    for v in (num, den):
        v[np.abs(v) <= 1e-12 * np.max(np.abs(v))] = 0.0
    return num, den


def model_variables(model: SubjectModel, sample_time_s: float = DEFAULT_SAMPLE_TIME_S) -> dict[str, Any]:
    """The variables of one subject model (see the module docstring), without the file-level ones."""
    bio = model.biofeedback
    n = 1 if bio.structure == "fopdt" else 2  # the FOPDT uses the first of the two declared states
    a, b, c = bio.state_space()
    ad, bd, _ = bio.discrete(sample_time_s)
    out: dict[str, Any] = {"subject": model.subject, "bio_structure": bio.structure}
    out["bio_num"], out["bio_den"] = _tf(a[:n, :n], b[:n], c[:, :n])
    out["bio_numd"], out["bio_dend"] = _tf(ad[:n, :n], bd[:n], c[:, :n])
    out["bio_delay_samples"] = float(bio.delay_samples(sample_time_s))
    out.update({f"bio_{k}": float(v) for k, v in bio.to_dict()["params"].items()})
    pa, pb = model.plant.state_space()
    pad, pbd = model.plant.discrete(sample_time_s)
    angle = np.array([[1.0, 0.0]])
    out["plant_num"], out["plant_den"] = _tf(pa, pb, angle)
    out["plant_numd"], out["plant_dend"] = _tf(pad, pbd, angle)
    out.update({f"plant_{k}": float(v) for k, v in model.plant.to_dict().items()})
    out["lever_arm_m"] = float(model.lever_arm_m)
    out["max_pressure_difference_n"] = float(model.max_pressure_difference_n)
    out.update({f"noise_{f.name}": float(getattr(model.noise, f.name)) for f in dataclasses.fields(model.noise)})
    return out


def bank_variables(models: Sequence[SubjectModel], weights: Sequence[float], representatives: Sequence[str],
                   sample_time_s: float = DEFAULT_SAMPLE_TIME_S) -> dict[str, Any]:
    """The variables of a model bank (see the module docstring), without the file-level ones."""
    return {"bank_size": float(len(models)), "bank_weights": np.asarray(weights, dtype=float),
            "bank_representatives": list(representatives),
            "bank_models": [model_variables(m, sample_time_s) for m in models]}


def controller_variables(path: str | Path, sample_time_s: float = DEFAULT_SAMPLE_TIME_S) -> dict[str, Any]:
    """The variables of a controller bank file (see the module docstring), without the file-level ones."""
    import inspect

    setting = load_controller_bank(path)
    data = read_json(path)
    defaults = {k: v.default for k, v in inspect.signature(ControllerBank).parameters.items()
                if v.default is not inspect.Parameter.empty and isinstance(v.default, float)}
    tf = float(defaults["derivative_time_constant_s"])
    row = lambda values: np.asarray(values, dtype=float)          # noqa: E731  (a 1xN row)
    return {"subject": str(data.get("subject", "")), "bank_note": setting.note,
            "machine_pid_kp": row([g.kp for g in setting.machine_pid]),
            "machine_pid_ki": row([g.ki for g in setting.machine_pid]),
            "machine_pid_kd": row([g.kd for g in setting.machine_pid]),
            "human_pd_kp": row([g.kp for g in setting.human_pd]), "human_pd_kd": row([g.kd for g in setting.human_pd]),
            "pid_derivative_time_constant_s": tf, "pid_filter_coefficient_n": 1.0 / tf if tf > 0 else math.inf,
            "pid_filter_pole": tf / (tf + sample_time_s), "pid_filter_gain": 1.0 / (tf + sample_time_s),
            "pid_bumpless_time_constant_s": float(defaults["bumpless_time_constant_s"]),
            "pid_tracking_time_constant_s": float(defaults["tracking_time_constant_s"])}


def _read(path: str | Path, sample_time_s: float) -> dict[str, Any]:
    """The export variables of a model or bank file, chosen by its ``schema``."""
    where = str(path)
    data = read_json(path)
    schema = data.get("schema") if isinstance(data, dict) else None
    if schema == MODEL_SCHEMA:
        return {"model_schema": schema, **model_variables(SubjectModel.from_dict(data, where=where), sample_time_s)}
    if schema == BANK_SCHEMA:
        models, weights = load_model_bank(path)
        reps = [str(e.get("representative") or m.subject) for e, m in zip(data["entries"], models)]
        return {"model_schema": schema, **bank_variables(models, weights, reps, sample_time_s)}
    if schema == CONTROLLERS_SCHEMA:
        return {"model_schema": schema, **controller_variables(path, sample_time_s)}
    raise InputError(f"not a subject model, model bank or controller bank: 'schema' must be {MODEL_SCHEMA!r}, "
                     f"{BANK_SCHEMA!r} or {CONTROLLERS_SCHEMA!r}", path=where, column="schema")


def _matlab(value: Any) -> Any:
    """``value`` as scipy.io.savemat writes it for MATLAB: lists as cells, dicts as structs, numbers double."""
    if isinstance(value, dict):
        return {k: _matlab(v) for k, v in value.items()}
    if isinstance(value, list):
        cell = np.empty((1, len(value)), dtype=object)
        for i, v in enumerate(value):
            cell[0, i] = _matlab(v)
        return cell
    if isinstance(value, np.ndarray):
        return value.astype(float)
    return value


def export_model(path: str | Path, out: str | Path, *, fmt: str | None = None,
                 sample_time_s: float = DEFAULT_SAMPLE_TIME_S) -> Path:
    """Write a subject model or model bank as MATLAB variables (``.mat``) or JSON; returns ``out``.

    Parameters
    ----------
    path : str or Path
        ``MODEL.json`` (``dammrl.submodels/1``), ``MODELBANK.json`` (``dammrl.model-bank/1``) or
        ``CONTROLLERS.json`` (``dammrl.controller-bank/1``).
    out : str or Path
        The file to write (atomically).
    fmt : {"mat", "json"}, optional
        Default: by the suffix of ``out``.
    sample_time_s : float
        Sample time of the discrete forms [s].

    Raises
    ------
    InputError
        A bad input file (naming it and the field), an unknown format, a sample time not > 0.
    """
    out = Path(out)
    fmt = fmt or out.suffix.lstrip(".").lower()
    if fmt not in FORMATS:
        raise InputError(f"unknown format {fmt!r} (expected one of {list(FORMATS)}, or a .mat/.json file name)",
                         path=out, column="--format")
    if isinstance(sample_time_s, bool) or not math.isfinite(sample_time_s) or sample_time_s <= 0:
        raise InputError(f"must be a finite number > 0, got {sample_time_s!r}", column="--sample-time")
    variables = {"export_format": EXPORT_FORMAT, **_read(path, sample_time_s), "sample_time_s": float(sample_time_s)}
    if fmt == "json":
        return write_json_atomic(out, jsonable(variables))
    with atomic_path(out) as tmp:
        scipy.io.savemat(tmp, _matlab(variables), appendmat=False, format="5", oned_as="row",
                         long_field_names=True)
    return out


__all__ = ["EXPORT_FORMAT", "DEFAULT_SAMPLE_TIME_S", "FORMATS", "model_variables", "bank_variables",
           "controller_variables", "export_model"]

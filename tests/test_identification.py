"""Identification: exact discretisation, known-parameter recovery on seeded synthetic data, structure choice."""

from __future__ import annotations

import json
import math
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

from identification.biofeedback_fit import (STRUCTURES, BiofeedbackEstimator, BiofeedbackExperiment, select_structure,
                                        simulate_experiment, whitening_filter)
from identification.subject_fit import IdentificationOptions, identify
from identification.lsq import expm_symbolic
from identification.plant_fit import PlantEstimator, PlantExperiment
from identification.recording import find_segments, load_recording, sidecar_path
from identification.statistics import aic, ar1_plus_white, fit_percent, jacobian_std, ljung_box
from identification.synthetic import SUBJECTS, Protocol, generate_recording, recordings_of, write_recording
from submodels.biofeedback import FOPDT, FOPDT_ODE, FOPDT_SS, SOPDT, SOPDT_ODE, SOPDT_SS
from submodels.subject import SubjectModel

DATA = Path(__file__).resolve().parents[1] / "data"
#: Done-when tolerances of issue 3.
TOL = {"gain_n": 0.05, "time_constant_s": 0.10, "natural_frequency_rad_s": 0.10, "damping_ratio": 0.10,
       "delay_s": 0.020, "inertia_kg_m2": 0.05, "damping_nm_s_per_rad": 0.05, "stiffness_nm_per_rad": 0.05}


def check_recovery(result, subject) -> dict[str, float]:
    """Assert the Done-when tolerances; return the errors (relative, delay in s)."""
    truth = subject.biofeedback.to_dict()
    assert result.biofeedback.structure == truth["structure"], subject.subject
    errs = {}
    for k, v in truth["params"].items():
        got = result.biofeedback.params[k]
        errs[k] = got - v if k == "delay_s" else got / v - 1
    for k in ("inertia_kg_m2", "damping_nm_s_per_rad", "stiffness_nm_per_rad"):
        errs[k] = result.plant.params[k] / getattr(subject.plant, k) - 1
    for k, e in errs.items():
        assert abs(e) <= TOL[k], f"{subject.subject} {k}: error {e:+.4f} beyond {TOL[k]}"
    return errs


# -- the model and its discretisation ---------------------------------------------------
def test_symbolic_expm_matches_scipy():
    rng = np.random.default_rng(1)
    m = ca.SX.sym("m", 3, 3)
    fn = ca.Function("e", [m], [expm_symbolic(m)])
    for scale in (0.01, 1.0, 15.0):
        a = rng.normal(size=(3, 3)) * scale
        np.testing.assert_allclose(np.array(fn(a)), scipy.linalg.expm(a), rtol=1e-10, atol=1e-12)


def test_fit_reuses_the_submodel_declarations():
    """The SS functions the fit uses are the ODEs declared in submodels (xdot = A x + B u)."""
    rng = np.random.default_rng(2)
    for ss, ode, p in ((FOPDT_SS, FOPDT_ODE, [17.0, 0.12]), (SOPDT_SS, SOPDT_ODE, [17.0, 9.0, 0.6])):
        a, b, _ = (np.array(m) for m in ss(p))
        x, u = rng.normal(size=2), 0.7
        np.testing.assert_allclose(np.array(ode(x, u, p)).ravel(), a @ x + b.ravel() * u, rtol=1e-12)
    assert STRUCTURES["fopdt"].state_space is FOPDT_SS and STRUCTURES["sopdt"].state_space is SOPDT_SS


@pytest.mark.parametrize("backend", ["casadi", "scipy"])
def test_fractional_delay_is_exact(backend):
    """Hand-computed case: FOPDT step response with a delay of 12.34 samples at 100 Hz."""
    dt, k, tau, delay = 0.01, 20.0, 0.09, 0.1234
    v = np.zeros(300)
    v[50:] = 1.0
    e = BiofeedbackExperiment(v, np.zeros(300), 0, 200, 300, dt, {})
    y = simulate_experiment(STRUCTURES["fopdt"], (k, tau), delay, e, backend=backend)
    t = np.arange(300) * dt - 0.5 - delay
    exact = np.where(t > 0, k * (1 - np.exp(-np.clip(t, 0, None) / tau)), 0.0)
    np.testing.assert_allclose(y, exact, atol=1e-9)


def noise_free_experiment(model, seconds=40.0, seed=0):
    """The 1 kHz sub-model simulation (delay in whole ms) sampled at 100 Hz: exact samples, no noise."""
    rng = np.random.default_rng(seed)
    v = np.zeros(int(seconds * 100))
    i = 100
    while i < v.size - 100:
        h = int(rng.integers(80, 250))
        v[i:i + h] = rng.choice([-2, -1, 1, 2, 0])
        i += h
    v[-100:] = 0
    dp = model.simulate(np.repeat(v, 10), 0.001)[::10] + 3.0  # plus a pressure offset
    return BiofeedbackExperiment(v, dp, 0, int(0.7 * v.size), v.size, 0.01, {"file": "synthetic"})


@pytest.mark.parametrize("model", [FOPDT(23.0, 0.11, 0.187), SOPDT(14.0, 10.0, 0.5, 0.213)],
                         ids=["fopdt", "sopdt"])
def test_noise_free_recovery_is_exact(model):
    est = BiofeedbackEstimator(model.structure, prewhiten=False).fit([noise_free_experiment(model)])
    for k, v in model.to_dict()["params"].items():
        assert est.params_[k] == pytest.approx(v, rel=1e-5, abs=1e-6), k
    assert est.nuisance_[0]["offset_n"] == pytest.approx(3.0, abs=1e-4)
    assert est.fit_percent_ > 99.99


# -- recovery on the bundled study ------------------------------------------------------
@pytest.fixture(scope="module")
def bundled_results():
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = identify(recordings_of(DATA, name))
        return cache[name]
    return get


@pytest.mark.parametrize("name", ["subject01", "subject02", "subject07"])
def test_recovery_bundled(bundled_results, name):
    """Reference FOPDT subject, an SOPDT subject and the sensor-drift case."""
    subj = next(s for s in SUBJECTS if s.subject == name)
    check_recovery(bundled_results(name), subj)


@pytest.mark.slow
def test_recovery_bundled_all_subjects(bundled_results):
    """Every bundled subject (hard cases included): structure and all parameters within tolerance."""
    worst: dict[str, float] = {}
    for subj in SUBJECTS:
        errs = check_recovery(bundled_results(subj.subject), subj)
        for k, e in errs.items():
            worst[k] = max(worst.get(k, 0.0), abs(e))
    assert set(worst) >= set(TOL)


def test_uncertainty_is_honest(bundled_results):
    """Errors against the truth are within 4 reported standard deviations (whitened residuals)."""
    for name in ("subject01", "subject02", "subject07"):
        res = bundled_results(name)
        subj = next(s for s in SUBJECTS if s.subject == name)
        for k, v in subj.biofeedback.to_dict()["params"].items():
            z = (res.biofeedback.params[k] - v) / res.biofeedback.std[k]
            assert abs(z) < 4, (name, k, z)
        assert res.biofeedback.whiteness["test"] == "ljung-box"
        assert res.biofeedback.noise["output_error_autocorrelation_lag1"] > 0.5  # coloured force variability
        assert abs(res.biofeedback.whiteness["autocorrelation_lag1"]) < 0.1  # whitened by the noise model


def test_noise_levels_are_estimated(bundled_results):
    res = bundled_results("subject01")
    truth = SUBJECTS[0].noise
    assert res.noise.human_noise_n == pytest.approx(truth.human_noise_n, rel=0.2)
    assert res.noise.pressure_noise_n == pytest.approx(truth.pressure_noise_n, rel=0.2)
    assert res.noise.human_noise_time_constant_s == pytest.approx(truth.human_noise_time_constant_s, rel=0.4)


@pytest.mark.parametrize("name, seed", [("subject03", 101), ("subject11", 102), ("subject09", 103)])
def test_structure_choice_on_fresh_seeds(tmp_path, name, seed):
    """FOPDT and SOPDT ground truth on recordings the tuning never saw."""
    i = [s.subject for s in SUBJECTS].index(name)
    path = write_recording(tmp_path / f"{name}.csv", generate_recording(SUBJECTS[i], np.random.default_rng(seed)))
    res = identify([path])
    assert res.biofeedback.structure == SUBJECTS[i].biofeedback.structure
    fits = {c.structure: c for c in res.candidates}
    assert set(fits) == {"fopdt", "sopdt"}
    if SUBJECTS[i].biofeedback.structure == "sopdt":
        assert fits["sopdt"].aic < fits["fopdt"].aic and fits["sopdt"].fit_percent > fits["fopdt"].fit_percent


def test_joint_fit_of_two_sessions(bundled_results):
    """subject08 (high noise) has two sessions fitted jointly, each with its own sensor nuisance."""
    res = bundled_results("subject08")
    check_recovery(res, SUBJECTS[7])
    assert len(res.biofeedback.nuisance) == 2 and len(res.plant.nuisance) == 2
    assert len(res.biofeedback.experiments) == 2
    single = BiofeedbackEstimator("fopdt").fit(
        [s for s in find_segments(load_recording(DATA / "subject08.csv.gz")) if s.kind == "biofeedback"])
    assert res.biofeedback.std["time_constant_s"] < single.param_std_["time_constant_s"]


def test_selection_rule_prefers_parsimony():
    base = dict(params={}, std={}, fit_percent_estimation=0.0, whiteness={}, nuisance=[], noise={},
                n_estimation=1, n_validation=1, n_params=1, solver={}, experiments=[])
    from identification.biofeedback_fit import BiofeedbackFit
    f = BiofeedbackFit(structure="fopdt", fit_percent=90.0, aic=100.0, **base)
    s_small = BiofeedbackFit(structure="sopdt", fit_percent=90.1, aic=90.0, **base)
    s_big = BiofeedbackFit(structure="sopdt", fit_percent=91.0, aic=90.0, **base)
    s_worse_aic = BiofeedbackFit(structure="sopdt", fit_percent=95.0, aic=101.0, **base)
    assert select_structure([s_small, f]).structure == "fopdt"
    assert select_structure([f, s_big]).structure == "sopdt"
    assert select_structure([f, s_worse_aic]).structure == "fopdt"


# -- result object and model file -------------------------------------------------------
def test_model_file_schema_and_round_trip(bundled_results, tmp_path):
    res = bundled_results("subject02")
    path = res.save(tmp_path / "m.json")
    data = json.loads(path.read_text())
    assert data["schema"] == "dammrl.submodels/1" and data["subject"] == "subject02"
    bio = data["biofeedback"]
    assert bio["structure"] == "sopdt"
    assert set(bio["params"]) == {"gain_n", "natural_frequency_rad_s", "damping_ratio", "delay_s"}
    assert set(bio["std"]) == set(bio["params"])
    for key in ("fit_percent", "aic", "whiteness"):
        assert key in bio
    assert [c["structure"] for c in data["candidates"]] == ["fopdt", "sopdt"]
    assert set(data["candidates"][0]["params"]) == {"gain_n", "time_constant_s", "delay_s"}
    assert set(data["plant"]["params"]) == {"inertia_kg_m2", "damping_nm_s_per_rad", "stiffness_nm_per_rad"}
    assert "fit_percent" in data["plant"] and set(data["plant"]["std"]) == set(data["plant"]["params"])
    model = SubjectModel.load(path)
    assert model.biofeedback == res.biofeedback.model()
    assert model.plant.inertia_kg_m2 == pytest.approx(res.plant.params["inertia_kg_m2"])
    assert model.lever_arm_m == 0.1 and model.max_pressure_difference_n == 50.0
    png = res.plot(tmp_path / "m.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_no_plant_segment_means_no_plant_entry(tmp_path):
    rec = generate_recording(SUBJECTS[0], np.random.default_rng(3), Protocol(plant_s=20.0))
    path = write_recording(tmp_path / "bio_only.csv", rec)
    side = json.loads(sidecar_path(path).read_text())
    side["segments"] = {"biofeedback": [[1.0, 45.0]]}  # the plant experiment left out
    sidecar_path(path).write_text(json.dumps(side))
    res = identify([path], options=IdentificationOptions(structures=("fopdt",)))
    assert res.plant is None
    data = res.to_dict()
    assert "plant" not in data
    assert SubjectModel.from_dict(data).plant == SubjectModel().plant  # the default pedal


# -- statistics -------------------------------------------------------------------------
def test_statistics_hand_computed():
    y = np.array([1.0, 2.0, 3.0, 4.0])
    assert fit_percent(y, y) == 100.0
    assert fit_percent(y, np.full(4, 2.5)) == pytest.approx(0.0)
    assert fit_percent(y, y + np.array([1, -1, 1, -1]) * math.sqrt(5) / 2) == pytest.approx(0.0)
    assert aic(2.0, 4, 1) == pytest.approx(4 * math.log(0.5) + 2 + 4 * (math.log(2 * math.pi) + 1))
    rng = np.random.default_rng(0)
    assert ljung_box(rng.normal(size=3000))["p_value"] > 0.01
    ar = np.zeros(3000)
    for k in range(1, 3000):
        ar[k] = 0.9 * ar[k - 1] + rng.normal()
    assert ljung_box(ar)["p_value"] < 1e-6
    dec = ar1_plus_white(ar + rng.normal(size=3000) * 1.0, 0.01)
    assert dec["white_std"] == pytest.approx(1.0, rel=0.25)
    assert dec["time_constant_s"] == pytest.approx(-0.01 / math.log(0.9), rel=0.3)
    a, b = whitening_filter({"coloured_std": 2.0, "white_std": 0.0, "time_constant_s": 0.1}, 0.01)
    assert (a, b) == (pytest.approx(math.exp(-0.1)), 0.0)


def test_jacobian_std_matches_linear_regression():
    rng = np.random.default_rng(4)
    x = np.column_stack([np.ones(200), rng.normal(size=200)])
    y = x @ [1.0, 2.0] + rng.normal(scale=0.3, size=200)
    beta, res, *_ = np.linalg.lstsq(x, y, rcond=None)
    r = x @ beta - y
    std, cov = jacobian_std(x, r)
    ref = (r @ r) / (200 - 2) * np.linalg.inv(x.T @ x)
    np.testing.assert_allclose(cov, ref, rtol=1e-10)
    np.testing.assert_allclose(std, np.sqrt(np.diag(ref)), rtol=1e-10)


def test_plant_estimator_from_motor_torque_alone(bundled_results):
    """Without the subject torque in the input the fit still runs but is worse (the default includes it)."""
    segs = [s for s in find_segments(load_recording(DATA / "subject11.csv.gz")) if s.kind == "plant"]
    with_subject = PlantEstimator().fit(segs)
    motor_only = PlantEstimator(subject_torque=False).fit(segs)
    assert with_subject.fit_percent_ > motor_only.fit_percent_
    for k in ("inertia_kg_m2", "damping_nm_s_per_rad", "stiffness_nm_per_rad"):
        assert with_subject.params_[k] == pytest.approx(getattr(SUBJECTS[10].plant, k), rel=0.05)
    assert isinstance(PlantExperiment.from_segment(segs[0], 0.3), PlantExperiment)


def test_reidentification_from_a_session_like_log(tmp_path):
    """Closed-loop session: the indicator changes every 0.1-1 s throughout, no plant experiment."""
    rng = np.random.default_rng(7)
    truth = FOPDT(26.0, 0.1, 0.21)
    n = 6000
    v = np.zeros(n)
    i = 50
    while i < n:
        h = int(rng.integers(10, 100))
        v[i:i + h] = rng.integers(-2, 3)
        i += h
    dp = truth.simulate(np.repeat(v, 10), 0.001)[::10] + rng.normal(0, 0.7, n)
    lines = ["time_s,ref_angle_deg,pedal_angle_deg,motor_torque_nm,front_pressure_n,back_pressure_n,vr_indicator,agent"]
    ang = 15 * np.sin(2 * np.pi * 0.2 * np.arange(n) * 0.01)
    for k in range(n):
        lines.append(f"{k * 0.01:.2f},{ang[k]:.3f},{ang[k]:.3f},{0.3 * ang[k]:.3f},{40 + dp[k]:.2f},40.00,{int(v[k])},a")
    path = tmp_path / "session.csv"
    path.write_text("\n".join(lines) + "\n")
    res = identify([path], subject="S")
    assert res.plant is None
    assert res.biofeedback.structure == "fopdt"
    for k, val in truth.to_dict()["params"].items():
        assert res.biofeedback.params[k] == pytest.approx(val, rel=0.05, abs=0.005), k

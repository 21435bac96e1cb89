"""Optional plant terms: Coulomb friction and gravity (``PlantEstimator(terms=...)``, ``--plant-terms``)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from identification.plant_fit import NonlinearTerms, PlantEstimator, PlantExperiment, simulate_experiment
from identification.recording import find_segments, load_recording
from identification.synthetic import Protocol, generate_recording, subject_by_name, write_recording
from submodels.plant import PedalParams
from submodels.subject import SubjectModel
from workbench.cli import main
from submodels.errors import InputError
from workbench import exit_codes

DATA = Path(__file__).resolve().parents[1] / "data"


def _experiment(torque_nm: np.ndarray, angle_rad: np.ndarray, dt_s: float) -> PlantExperiment:
    n = torque_nm.size
    return PlantExperiment(torque_nm=torque_nm, angle_rad=angle_rad, start=0, split=n // 2, stop=n, dt_s=dt_s,
                           source={})


def test_the_fit_model_is_the_pedal_simulator_at_the_sub_step():
    """Fit-side simulation == PedalParams.simulate at dt / m with the torque held over each sample."""
    rng = np.random.default_rng(0)
    dt, m = 0.01, 10
    torque = np.repeat(rng.uniform(-3.0, 3.0, 40), 5)
    pedal = PedalParams(0.05, 2.0, 10.0, coulomb_friction_nm=1.8, gravity_torque_nm=1.0)
    x0 = (0.05, -0.2)
    ref = pedal.simulate(np.repeat(torque, m), dt / m, x0=x0, saturate=False)[::m, 0][:torque.size]
    assert np.ptp(ref) < 0.5  # inside the stops, so they play no part
    exp = _experiment(torque, np.zeros_like(torque), dt)
    nl = NonlinearTerms(1.8, 1.0, pedal.coulomb_smoothing_rad_s, m)
    got = simulate_experiment([0.05, 2.0, 10.0], x0, 0.0, exp, nonlinear=nl)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    # without friction and gravity the sub-stepped model is the exact ZOH over the sample
    linear = simulate_experiment([0.05, 2.0, 10.0], x0, 0.3, exp)
    zero = simulate_experiment([0.05, 2.0, 10.0], x0, 0.3, exp, nonlinear=NonlinearTerms(0.0, 0.0, 0.05, m))
    np.testing.assert_allclose(zero, linear, rtol=0, atol=1e-12)


def _plant_segments(tmp_path, coulomb_nm, gravity_nm, amplitude_rad, seed):
    base = subject_by_name("subject01")
    subject = dataclasses.replace(base, plant=dataclasses.replace(
        base.plant, coulomb_friction_nm=coulomb_nm, gravity_torque_nm=gravity_nm))
    rec = generate_recording(subject, np.random.default_rng(seed), Protocol(angle_amplitude_rad=amplitude_rad))
    path = write_recording(tmp_path / f"friction{seed}.csv", rec)
    return subject.plant, [s for s in find_segments(load_recording(path)) if s.kind == "plant"]


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_coulomb_friction_is_recovered(tmp_path, seed):
    """Fc = 1.8 N m (the M1's, uncompensated), +-0.3 rad excitation, bundled noise levels.

    Measured over seeds 1-7: worst J 6.4 %, b 6.2 %, k 1.2 %, Fc 2.1 %; the linear fit of the
    same data is useless (validation fit -62 % to 47 %, seeds 1-4)."""
    truth, segs = _plant_segments(tmp_path, 1.8, 0.0, 0.3, seed)
    fit = PlantEstimator(terms=("coulomb",)).fit(segs).fit_
    assert fit.params["coulomb_friction_nm"] == pytest.approx(1.8, rel=0.05)
    assert fit.params["inertia_kg_m2"] == pytest.approx(truth.inertia_kg_m2, rel=0.08)
    assert fit.params["damping_nm_s_per_rad"] == pytest.approx(truth.damping_nm_s_per_rad, rel=0.08)
    assert fit.params["stiffness_nm_per_rad"] == pytest.approx(truth.stiffness_nm_per_rad, rel=0.05)
    assert fit.params["coulomb_smoothing_rad_s"] == truth.coulomb_smoothing_rad_s
    assert "gravity_torque_nm" not in fit.params and fit.solver["terms"] == ["coulomb"]
    assert fit.solver["substeps"] == 10 and fit.fit_percent > 90.0
    linear = PlantEstimator().fit(segs).fit_
    assert linear.fit_percent < 60.0


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_gravity_is_recovered_roughly_from_a_large_excursion(tmp_path, seed):
    """G = 1 N m. A constant torque is the bias's, so G shows only through cos(theta) over the
    excursion: with +-0.5 rad, G comes within 23 % (seeds 1-4) while J, b, k stay within 1 %."""
    truth, segs = _plant_segments(tmp_path, 0.0, 1.0, 0.5, seed)
    fit = PlantEstimator(terms=("gravity",)).fit(segs).fit_
    assert fit.params["gravity_torque_nm"] == pytest.approx(1.0, rel=0.3)
    for name in ("inertia_kg_m2", "damping_nm_s_per_rad", "stiffness_nm_per_rad"):
        assert fit.params[name] == pytest.approx(getattr(truth, name), rel=0.05), name


def test_friction_on_a_compensated_pedal_comes_out_zero():
    """Bundled subject01 (no friction): Fc at its bound 0 and J, b, k as the linear fit's."""
    segs = [s for s in find_segments(load_recording(DATA / "subject01.csv.gz")) if s.kind == "plant"]
    linear = PlantEstimator().fit(segs).fit_
    fit = PlantEstimator(terms=["coulomb"]).fit(segs).fit_
    assert 0.0 <= fit.params["coulomb_friction_nm"] < 0.05
    for name in ("inertia_kg_m2", "damping_nm_s_per_rad", "stiffness_nm_per_rad"):
        assert fit.params[name] == pytest.approx(linear.params[name], rel=0.02), name
    assert fit.pedal().coulomb_friction_nm == fit.params["coulomb_friction_nm"]


def test_unknown_or_bad_term_settings_are_refused():
    with pytest.raises(InputError, match=r"column 'terms': unknown plant term 'viscous'"):
        PlantEstimator(terms=("viscous",))
    with pytest.raises(InputError, match="coulomb_smoothing_rad_s must be positive"):
        PlantEstimator(terms=("coulomb",), coulomb_smoothing_rad_s=0.0)
    with pytest.raises(InputError, match="nonlinear_step_s must be positive"):
        PlantEstimator(terms=("coulomb",), nonlinear_step_s=float("nan"))


def test_cli_fits_the_terms_into_the_model_file(tmp_path, capsys):
    _, segs = _plant_segments(tmp_path, 1.8, 0.0, 0.3, 2)
    out = tmp_path / "m.json"
    rc = main(["identify", str(segs[0].recording.path), "--subject", "F", "--out", str(out), "--no-plot",
               "--plant-terms", "coulomb"])
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["plant"]["params"]["coulomb_friction_nm"] == pytest.approx(1.8, rel=0.05)
    assert "coulomb_friction_nm" in data["plant"]["std"]
    model = SubjectModel.load(out)
    assert model.plant.coulomb_friction_nm == pytest.approx(1.8, rel=0.05)
    capsys.readouterr()
    bad = tmp_path / "bad.json"
    assert main(["identify", str(segs[0].recording.path), "--out", str(bad), "--plant-terms", "coulomb,spring"]) == exit_codes.BAD_INPUT
    assert "column '--plant-terms': unknown plant term 'spring'" in capsys.readouterr().err
    assert not bad.exists()

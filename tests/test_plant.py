"""Pedal plant: ZOH exactness, CasADi declaration, stops, validation."""

import math

import casadi as ca
import numpy as np
import pytest
import scipy.signal

from submodels.plant import PEDAL_ODE, PedalParams, apply_stops
from submodels.errors import ConfigError


def test_zoh_matches_scipy_cont2discrete():
    p = PedalParams(inertia_kg_m2=0.05, damping_nm_s_per_rad=2.0, stiffness_nm_per_rad=10.0)
    ad, bd = p.discrete(1e-3)
    a = np.array([[0, 1], [-10 / 0.05, -2 / 0.05]])
    b = np.array([[0], [1 / 0.05]])
    ad_ref, bd_ref, *_ = scipy.signal.cont2discrete((a, b, np.eye(2), np.zeros((2, 1))), 1e-3, method="zoh")
    np.testing.assert_allclose(ad, ad_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(bd, bd_ref, rtol=1e-12, atol=1e-14)


def test_static_gain_is_one_over_stiffness():
    p = PedalParams()
    x = p.simulate(np.full(20000, 1.5), 1e-3)
    assert x[-1, 0] == pytest.approx(1.5 / p.stiffness_nm_per_rad, rel=1e-6)
    assert x[-1, 1] == pytest.approx(0.0, abs=1e-8)


def test_casadi_ode_matches_equation_of_motion():
    p = PedalParams(coulomb_friction_nm=1.8, gravity_torque_nm=1.0)
    x, tau = np.array([0.2, -0.4]), 3.0
    xdot = np.asarray(PEDAL_ODE(x, tau, p.casadi_params)).ravel()
    J, b, k = p.inertia_kg_m2, p.damping_nm_s_per_rad, p.stiffness_nm_per_rad
    expected = (tau - b * x[1] - k * x[0] - 1.8 * math.tanh(x[1] / p.coulomb_smoothing_rad_s)
                - 1.0 * math.cos(x[0])) / J
    assert xdot[0] == pytest.approx(x[1])
    assert xdot[1] == pytest.approx(expected, rel=1e-12)
    assert isinstance(PEDAL_ODE, ca.Function) and PEDAL_ODE.name_in() == ["x", "u", "p"]


def test_stops_clamp_angle_and_stop_motion_into_the_stop():
    th = np.array([1.0, -1.0, 0.1, 0.7])
    om = np.array([2.0, -3.0, 1.0, -1.0])
    lo, hi = -0.5, 0.7
    th, om, hit = apply_stops(th, om, lo, hi)
    np.testing.assert_allclose(th, [0.7, -0.5, 0.1, 0.7])
    np.testing.assert_allclose(om, [0.0, 0.0, 1.0, -1.0])  # moving away from a stop is allowed
    np.testing.assert_array_equal(hit, [True, True, False, True])


def test_simulation_saturates_and_respects_stops():
    p = PedalParams()
    x = p.simulate(np.full(3000, 500.0), 1e-3)          # saturates at 43.7 N m, then hits the stop
    assert x[:, 0].max() == pytest.approx(p.rom_plantar_rad)
    assert np.all(np.isfinite(x))


@pytest.mark.parametrize("field, value, match", [
    ("inertia_kg_m2", 0.0, "inertia_kg_m2.*> 0"),
    ("damping_nm_s_per_rad", -1.0, "damping_nm_s_per_rad.*>= 0"),
    ("stiffness_nm_per_rad", float("nan"), "stiffness_nm_per_rad.*finite"),
])
def test_invalid_parameters_name_the_field(field, value, match):
    with pytest.raises(ConfigError, match=match):
        PedalParams(**{field: value})


def test_from_dict_rejects_unknown_key():
    with pytest.raises(ConfigError, match="massss"):
        PedalParams.from_dict({"massss": 1.0})

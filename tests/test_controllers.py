"""Discrete PD/PID sub-controller banks: difference equations, switching, anti-windup."""

import numpy as np
import pytest
import scipy.signal

from submodels.controllers import ControllerBank, PIDGains
from submodels.errors import ConfigError

DT = 1e-3


def run(bank, errors, index=None):
    out = []
    for k, e in enumerate(errors):
        if index is not None:
            bank.select(index[k])
        out.append(bank.step(np.array([e]))[0])
    return np.array(out)


@pytest.mark.parametrize("gains", [PIDGains(24, 2.4, 24), PIDGains(12, 1.2, 12), PIDGains(5, 0.0, 0.1)])
def test_step_equals_transfer_function(gains):
    bank = ControllerBank([gains], DT)
    rng = np.random.default_rng(3)
    e = rng.standard_normal(500)
    tf = bank.transfer_function(0)
    num, den = np.asarray(tf.num[0][0], float), np.asarray(tf.den[0][0], float)
    expected = scipy.signal.lfilter(num, den, e)
    np.testing.assert_allclose(run(bank, e), expected, rtol=1e-9, atol=1e-9)


def test_hand_computed_first_samples():
    # Kp=2, Ki=10, Kd=0.5, Tf=0.01, dt=0.001: a = 0.01/0.011, c = 1/0.011
    bank = ControllerBank([PIDGains(2.0, 10.0, 0.5)], DT, derivative_time_constant_s=0.01)
    c = 1 / 0.011
    u = run(bank, [1.0, 1.0])
    assert u[0] == pytest.approx(2.0 + 0.0 + 0.5 * c * 1.0)               # z[0] = 0, d[0] = c
    assert u[1] == pytest.approx(2.0 + 10.0 * DT + 0.5 * (0.01 / 0.011) * c)  # z[1] = dt, d[1] = a c


def test_bumpless_switch_keeps_output_continuous():
    gains = [PIDGains(24, 2.4, 24), PIDGains(6, 0.6, 6)]
    e = np.full(800, 0.2)
    idx = np.r_[np.zeros(200, int), np.ones(600, int)]
    with_bl = run(ControllerBank(gains, DT, bumpless_time_constant_s=0.05), e, idx)
    without = run(ControllerBank(gains, DT, bumpless_time_constant_s=0.0), e, idx)
    jump_bl = abs(with_bl[200] - with_bl[199])
    jump_raw = abs(without[200] - without[199])
    assert jump_raw == pytest.approx(18 * 0.2, rel=0.05)   # (24 - 6) * 0.2 rad from the P term alone
    assert jump_bl < 0.01 * jump_raw
    # the offset decays: 12 time constants after the switch the outputs agree
    assert with_bl[-1] == pytest.approx(without[-1], abs=1e-3)


def test_back_calculation_limits_windup():
    # Kp=1, Ki=50 saturated at 5 with e=1 for 2 s, then e=-1. With back-calculation (Tt=0.05 s)
    # the integrator settles where e + (u - v)/(Ki Tt) = 0: v = 5 + 2.5, z = 0.13 rad s, so the
    # output turns negative once z < 1/50, i.e. about 0.11 s after the reversal. Without
    # anti-windup z reaches 2 rad s and the output stays saturated for about 2 s.
    gains = [PIDGains(1.0, 50.0, 0.0)]
    e = np.r_[np.full(2000, 1.0), np.full(400, -1.0)]
    aw = ControllerBank(gains, DT, output_limit=5.0, tracking_time_constant_s=0.05)
    u_aw = run(aw, e)
    wound = ControllerBank(gains, DT, output_limit=5.0, tracking_time_constant_s=1e9)
    u_wound = run(wound, e)
    assert np.all(np.abs(u_aw) <= 5.0)
    first_negative = np.argmax(u_aw[2000:] < 0)
    assert 0.09 < first_negative * DT < 0.13
    assert np.all(u_wound[2000:] == 5.0)


def test_vectorised_loops_are_independent():
    bank = ControllerBank([PIDGains(3, 1, 0.2), PIDGains(1, 0, 0)], DT)
    bank.reset(2, index=np.array([0, 1]))
    out = bank.step(np.array([1.0, 1.0]))
    single = ControllerBank([PIDGains(3, 1, 0.2)], DT)
    assert out[0] == pytest.approx(single.step(np.array([1.0]))[0])
    assert out[1] == pytest.approx(1.0)


def test_gain_parsing_and_errors():
    assert PIDGains.from_any([30, 0.2]) == PIDGains(kp=30, ki=0, kd=0.2)
    assert PIDGains.from_any([24, 2.4, 24]) == PIDGains(24, 2.4, 24)
    with pytest.raises(ConfigError, match=r"gains.*\[kp, kd\] or \[kp, ki, kd\]"):
        PIDGains.from_any([1, 2, 3, 4])
    with pytest.raises(ConfigError, match="kp.*>= 0"):
        PIDGains(kp=-1)
    with pytest.raises(ConfigError, match="index out of range"):
        ControllerBank([PIDGains(1)], DT).select(3)

"""Biofeedback sub-models against analytic and scipy responses."""

import numpy as np
import pytest
import scipy.signal

from submodels.biofeedback import FOPDT, SOPDT, biofeedback_from_dict
from submodels.errors import ConfigError

DT = 1e-3


def test_fopdt_step_response_is_analytic():
    m = FOPDT(gain_n=25.0, time_constant_s=0.12, delay_s=0.2)
    y = m.simulate(np.ones(1500), DT)
    t = np.arange(1500) * DT
    expected = np.where(t >= 0.2, 25.0 * (1 - np.exp(-(t - 0.2) / 0.12)), 0.0)
    np.testing.assert_allclose(y, expected, atol=1e-9)


def test_sopdt_step_matches_scipy():
    m = SOPDT(gain_n=15.0, natural_frequency_rad_s=9.0, damping_ratio=0.4, delay_s=0.0)
    t = np.arange(2000) * DT
    _, y_ref = scipy.signal.step(([15.0 * 81.0], [1.0, 2 * 0.4 * 9.0, 81.0]), T=t)
    np.testing.assert_allclose(m.simulate(np.ones(2000), DT), y_ref, atol=1e-6)


def test_delay_is_rounded_to_samples():
    assert FOPDT(delay_s=0.1904).delay_samples(DT) == 190
    y = FOPDT(gain_n=1.0, time_constant_s=0.05, delay_s=0.05).simulate(np.ones(100), DT)
    assert y[50] == 0.0 and y[51] > 0.0


def test_round_trip_and_validation():
    m = SOPDT(gain_n=12.0, natural_frequency_rad_s=10.0, damping_ratio=0.8, delay_s=0.15)
    assert biofeedback_from_dict(m.to_dict()) == m
    with pytest.raises(ConfigError, match="unknown biofeedback structure 'pid'"):
        biofeedback_from_dict({"structure": "pid", "params": {}})
    with pytest.raises(ConfigError, match="missing fopdt parameter"):
        biofeedback_from_dict({"structure": "fopdt", "params": {"gain_n": 1.0}}, where="m.json")
    with pytest.raises(ConfigError, match=r"m.json.*time_constant_s.*> 0"):
        biofeedback_from_dict({"structure": "fopdt", "params": {"gain_n": 1.0, "time_constant_s": -1,
                                                                "delay_s": 0.1}}, where="m.json")

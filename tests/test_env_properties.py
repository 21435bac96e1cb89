"""Property test: random action sequences and seeds never produce NaN/inf or an unbounded state."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from rl.simulator import BatchedRehabSim
from submodels.subject import SubjectModel

LIMITS = SubjectModel().plant


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), setting=st.integers(1, 8),
       actions=st.lists(st.tuples(st.integers(0, 4), st.integers(0, 1)), min_size=1, max_size=40))
def test_random_actions_keep_everything_finite_and_bounded(seed, setting, actions):
    sim = BatchedRehabSim(setting, n_envs=1, seed=seed)
    lo, hi = LIMITS.angle_limits_rad
    for a_h, a_m in actions:
        obs_h, obs_m, reward, term, trunc, info = sim.step(np.array([a_h]), np.array([a_m]))
        state = sim.state_summary()
        values = [obs_h, obs_m, reward, *state.values(), *(v for v in info.values() if v.dtype.kind == "f")]
        for v in values:
            assert np.all(np.isfinite(v[~np.isnan(v)] if v is info.get("episode_return") else v))
        assert lo <= state["angle_rad"][0] <= hi
        assert abs(state["velocity_rad_s"][0]) < 20.0
        assert abs(state["pressure_difference_n"][0]) < 500.0
        assert abs(state["integrator"][0]) < 50.0
        assert abs(info["motor_torque_nm"][0]) <= LIMITS.torque_limit_nm + 1e-9

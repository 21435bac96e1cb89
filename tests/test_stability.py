"""Every machine PID and human PD gain set of the paper's 8 settings is stable on the default plant."""

import control as ct
import numpy as np
import pytest

from rl.simulator import BatchedRehabSim, EnvConfig
from submodels.controllers import ControllerBank
from submodels.settings import load_setting, load_settings
from submodels.subject import SubjectModel

DT = EnvConfig().dt_plant_s
SUBJECT = SubjectModel()
ALL = load_settings()
MACHINE_GAINS = sorted({g for s in ALL.values() for g in s.machine_pid}, key=lambda g: g.kp)
HUMAN_GAINS = sorted({g for s in ALL.values() for g in s.human_pd}, key=lambda g: g.kp)


def plant_dt():
    a, b = SUBJECT.plant.state_space()
    return ct.c2d(ct.ss(a, b, [[1.0, 0.0]], [[0.0]]), DT, method="zoh")


def controller(gains):
    return ControllerBank([gains], DT, derivative_time_constant_s=EnvConfig().derivative_time_constant_s
                          ).transfer_function(0)


@pytest.mark.parametrize("gains", MACHINE_GAINS, ids=lambda g: f"PID{g.kp:g}")
def test_machine_pid_closed_loop_poles_inside_unit_circle(gains):
    loop = ct.feedback(controller(gains) * plant_dt(), 1)
    assert np.max(np.abs(ct.poles(loop))) < 1.0


@pytest.mark.parametrize("number", sorted(ALL))
def test_full_chain_of_each_setting_is_stable(number):
    """Indicator and reference -> angle through biofeedback, human PD, machine PID and plant.

    The pure delay of the biofeedback model is a feedforward shift and cannot change stability,
    so it is left out of the pole computation.
    """
    s = load_setting(number)
    bf = SUBJECT.biofeedback
    a, b, c = bf.state_space()
    # v -> dp [N]; minreal drops the unused second state of the two-state FOPDT form (a pole at z = 1
    # that is neither controllable nor observable)
    gh = ct.minreal(ct.tf(ct.c2d(ct.ss(a, b, c, [[0.0]]), DT, method="zoh")), verbose=False)
    p = plant_dt()
    for mg in s.machine_pid:
        closed = ct.feedback(p, controller(mg))                              # torque -> angle, PID in the loop
        for hg in s.human_pd:
            human_torque = (controller(hg) * (1.0 / SUBJECT.max_pressure_difference_n)
                            + SUBJECT.lever_arm_m) * gh                      # v -> PD drive + r dp
            chain = closed * human_torque
            poles = ct.poles(chain)
            assert np.all(np.abs(poles) < 1.0), (number, mg, hg, np.max(np.abs(poles)))


@pytest.mark.parametrize("number", sorted(ALL))
def test_short_simulation_with_fixed_actions_stays_bounded(number):
    sim = BatchedRehabSim(number, n_envs=5 * 2, seed=number)
    human = np.repeat(np.arange(5), 2)
    machine = np.tile(np.arange(2), 5)
    lo, hi = SUBJECT.plant.angle_limits_rad
    for _ in range(50):                                                      # 5 s
        obs_h, obs_m, reward, term, trunc, info = sim.step(human, machine)
        state = sim.state_summary()
        for arr in (obs_h, obs_m, reward, state["angle_rad"], state["velocity_rad_s"]):
            assert np.all(np.isfinite(arr))
        assert np.all((state["angle_rad"] >= lo) & (state["angle_rad"] <= hi))
        assert np.all(np.abs(state["velocity_rad_s"]) < 20.0)
        assert np.all(np.abs(info["motor_torque_nm"]) <= SUBJECT.plant.torque_limit_nm + 1e-9)


def test_negative_control_100hz_pid_on_light_pedal_is_unstable():
    """SPEC section 1: a 100 Hz PID with J = 0.01 is not stable (Kd = 24 puts a pole near -2400 rad/s)."""
    from submodels.plant import PedalParams
    from submodels.controllers import PIDGains

    light = PedalParams(inertia_kg_m2=0.01)
    a, b = light.state_space()
    p = ct.c2d(ct.ss(a, b, [[1.0, 0.0]], [[0.0]]), 0.01, method="zoh")
    c = ControllerBank([PIDGains(24, 2.4, 24)], 0.01).transfer_function(0)
    assert np.max(np.abs(ct.poles(ct.feedback(c * p, 1)))) > 1.0

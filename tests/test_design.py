"""Bank design (identification.design): constraints checked by simulation, presets dominated, BANK.json."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from identification.design import (SCHEMA, DesignSpec, design_bank, design_machine_bank, load_controller_bank,
                                   torque_budgets)
from identification.design.metrics import ExerciseSpec, exercise_torque_nm, machine_pid_metrics
from submodels.controllers import PIDGains
from submodels.settings import load_settings
from submodels.subject import SubjectModel
from submodels.errors import ConfigError, InputError
from workbench import exit_codes

PM_MIN, OS_MAX = 45.0, 10.0


def _distinct_presets():
    out = []
    for s in load_settings().values():
        for g in s.machine_pid:
            if g not in out:
                out.append(g)
    return out


@pytest.fixture(scope="module")
def subject():
    return SubjectModel()


@pytest.fixture(scope="module")
def bank(subject):
    return design_bank(subject)


@pytest.fixture(scope="module")
def preset_metrics(subject):
    gains = _distinct_presets()
    return gains, machine_pid_metrics(gains, subject.plant, ExerciseSpec())


def _check_by_simulation(members, plant, budgets):
    """Recompute every member's metrics from scratch (simulation + python-control), not from the design."""
    mets = machine_pid_metrics([m.gains for m in members], plant, ExerciseSpec())
    for m, budget in zip(mets, budgets):
        assert m.stable
        assert m.min_phase_margin_deg >= PM_MIN - 1e-6, m.min_phase_margin_deg
        assert m.sim_overshoot_percent <= OS_MAX + 1e-6, m.sim_overshoot_percent      # simulated step
        assert m.overshoot_percent <= OS_MAX + 1e-6                                    # ct.step_info
        assert m.peak_torque_nm <= budget * (1 + 1e-9)                                 # simulated trajectory
        assert m.peak_torque_nm <= plant.torque_limit_nm
    return mets


@pytest.mark.slow
def test_default_bank_meets_every_constraint_in_closed_loop_simulation(bank, subject):
    budgets = torque_budgets(subject.plant, ExerciseSpec(), DesignSpec())
    assert len(bank.machine) == 3 and budgets[-1] == subject.plant.torque_limit_nm
    mets = _check_by_simulation(bank.machine, subject.plant, budgets)
    assert bank.all_constraints_met
    # gentle to stiff: more torque allowed, less tracking error
    peaks = [m.peak_torque_nm for m in mets]
    ises = [m.tracking_ise_rad2_s for m in mets]
    assert peaks == sorted(peaks) and ises == sorted(ises, reverse=True)
    assert budgets[0] == pytest.approx(0.5 * exercise_torque_nm(subject.plant, ExerciseSpec()))
    # the stiffest member tracks within 0.1 deg RMS
    assert mets[-1].tracking_rms_deg < 0.1


@pytest.mark.slow
def test_bank_at_the_presets_torques_has_lower_ise(subject, preset_metrics):
    """A bank designed at the peak torques of the paper's machine PIDs beats each of them."""
    gains, pm = preset_metrics
    budgets = tuple(m.peak_torque_nm for m in pm)
    members = design_machine_bank(subject.plant, ExerciseSpec(), DesignSpec(torque_budgets_nm=budgets))
    mets = _check_by_simulation(members, subject.plant, budgets)
    for g, p, d in zip(gains, pm, mets):
        assert d.peak_torque_nm <= p.peak_torque_nm
        assert d.tracking_ise_rad2_s < p.tracking_ise_rad2_s, (g, d.tracking_ise_rad2_s, p.tracking_ise_rad2_s)


def test_human_bank_spans_the_target_torque_range(bank, subject):
    tau_ex = exercise_torque_nm(subject.plant, ExerciseSpec())
    assert [h.indicator_level for h in bank.human] == [2, 1]
    drives = [h.metrics.drive_torque_nm for h in bank.human]
    np.testing.assert_allclose(drives, [1.5 * tau_ex, 0.5 * tau_ex], rtol=1e-9)
    k, dp_max = subject.biofeedback.gain_n, subject.max_pressure_difference_n
    for h in bank.human:                                    # Kp K |v| / dp_max = target
        assert h.gains.kp * k * h.indicator_level / dp_max == pytest.approx(h.target_torque_nm)
        assert h.gains.kd == pytest.approx(0.01 * h.gains.kp)
    # a subject with twice the biofeedback gain gets half the PD gains
    import dataclasses
    strong = dataclasses.replace(subject, biofeedback=dataclasses.replace(subject.biofeedback, gain_n=2 * k))
    from identification.design import design_human_bank
    hb = design_human_bank(strong)
    np.testing.assert_allclose([h.gains.kp for h in hb], [h.gains.kp / 2 for h in bank.human], rtol=1e-12)


def test_presets_evaluated_with_the_same_metrics(bank, preset_metrics):
    gains, pm = preset_metrics
    pre = bank.presets["machine_pid"]
    assert [PIDGains(**p["gains"]) for p in pre] == gains
    for p, m in zip(pre, pm):
        assert p["metrics"]["tracking_ise_rad2_s"] == pytest.approx(m.tracking_ise_rad2_s)
    assert sorted(pre[0]["settings"]) == [1, 3, 5, 8]
    assert {p["indicator_level"] for p in bank.presets["human_pd"]} == {1, 2}


# ---------------------------------------------------------------------------------------
# BANK.json
# ---------------------------------------------------------------------------------------
def test_bank_json_round_trip(bank, tmp_path):
    path = bank.save(tmp_path / "BANK.json")
    data = json.loads(path.read_text())
    assert data["schema"] == SCHEMA and "reward" not in data
    assert data["machine_pid"][0]["metrics"]["tracking_ise_rad2_s"] > 0
    setting = load_controller_bank(path)
    assert setting.machine_pid == tuple(m.gains for m in bank.machine)
    assert setting.human_pd == tuple(h.gains for h in bank.human)
    assert setting.reward.tracking == 1.0 and setting.number == 0
    data["reward"] = {"tracking": 1, "comfort": 8, "effort": 1}
    data["number"] = 7
    (tmp_path / "b2.json").write_text(json.dumps(data))
    s2 = load_controller_bank(tmp_path / "b2.json")
    assert (s2.reward.comfort, s2.number) == (8.0, 7)


def test_bank_json_errors_name_file_and_field(bank, tmp_path):
    data = bank.to_dict()
    cases = [({**data, "schema": "x"}, "schema"),
             ({**data, "machine_pid": []}, "machine_pid"),
             ({**data, "machine_pid": [{"gains": {"kp": -1, "ki": 0, "kd": 0}}]}, r"machine_pid\[0\].gains.kp"),
             ({**data, "human_pd": [{"metrics": {}}]}, r"human_pd\[0\]"),
             ({**data, "reward": {"tracking": -1}}, "reward.tracking")]
    for i, (d, field) in enumerate(cases):
        p = tmp_path / f"bad{i}.json"
        p.write_text(json.dumps(d))
        with pytest.raises(InputError, match=field) as exc:
            load_controller_bank(p)
        assert f"bad{i}.json" in str(exc.value)


def test_designed_bank_runs_in_the_environment(bank, tmp_path):
    from rl.simulator import BatchedRehabSim

    setting = load_controller_bank(bank.save(tmp_path / "BANK.json"))
    sim = BatchedRehabSim(setting, n_envs=3, seed=0)
    assert sim.n_machine_actions == 3
    for k in range(5):
        *_, info = sim.step(np.array([4, 3, 0]), np.array([0, 1, 2]))
    assert np.all(np.isfinite(info["motor_torque_nm"]))


def test_design_spec_validation_names_the_field():
    with pytest.raises(ConfigError, match="design.bank_size"):
        DesignSpec(bank_size=0)
    with pytest.raises(ConfigError, match="design.phase_margin_min_deg"):
        DesignSpec(phase_margin_min_deg=95)
    with pytest.raises(ConfigError, match=r"design.torque_budgets_nm\[1\]"):
        DesignSpec(torque_budgets_nm=(1.0, -2.0))
    with pytest.raises(ConfigError, match="design.human_torque_range_nm"):
        DesignSpec(human_torque_range_nm=(3.0, 1.0))


@pytest.mark.slow
def test_workbench_design_cli(tmp_path, subject, capsys):
    from workbench.cli import main

    model = tmp_path / "model.json"
    subject.save(model)
    out = tmp_path / "BANK.json"
    assert main(["design", "--model", str(model), "--bank-size", "1", "--reward-setting", "5",
                 "--out", str(out)]) == 0
    s = load_controller_bank(out)
    assert len(s.machine_pid) == 1 and s.reward.comfort == 8.0
    assert main(["design", "--model", str(tmp_path / "missing.json"), "--out", str(tmp_path / "B2.json")]) == exit_codes.BAD_INPUT
    assert "missing.json" in capsys.readouterr().err
    assert not (tmp_path / "B2.json").exists()
    assert main(["design", "--model", str(model), "--bank-size", "0", "--out", str(tmp_path / "B3.json")]) == exit_codes.BAD_INPUT
    assert "--bank-size" in capsys.readouterr().err

"""One sensor sample of :class:`workbench.robot.runtime.DeployRuntime`: estimator, checks, decision, command, log row.

:class:`_SampleStep` holds the per-sample methods (mixed into ``DeployRuntime``, whose attributes
they use), in the order of the runtime's module docstring: estimate, check, decide every
decision period as :class:`rl.simulator.BatchedRehabSim` does, send one command, append the row.
"""

from __future__ import annotations

import math
import time

import numpy as np

from rl.simulator import reference_angle_deg
from submodels.servo import reference_sine_rates
from submodels.settings import INDICATOR_LEVELS
from workbench.robot import operator as op
from workbench.robot import protocol as proto
from workbench.robot.deploy_result import _SessionState
from workbench.robot.safety import CommandProposal, SafeCommandChannel, Trip
from workbench.robot.session_log import SessionLogWriter


class _SampleStep:
    """The per-sample step of :class:`workbench.robot.runtime.DeployRuntime` (a mixin of its methods)."""

    def _on_sample(self, frame: proto.SensorFrame, st: "_SessionState", channel: SafeCommandChannel,
                   log: SessionLogWriter, link: proto.Link) -> Trip | None:
        t0 = time.perf_counter()
        st.lsl_time_s = round(self.lsl_clock(), 6)      # the stamp of its row and its LSL samples
        if st.first_lsl_time_s is None:
            st.first_lsl_time_s, st.first_time_s = st.lsl_time_s, frame.time_s
        st.arrivals.append(self.clock())
        theta = frame.angle_rad
        dp = frame.front_pressure_n - frame.back_pressure_n
        t_session = self.pause.session_time_s(frame.time_s)      # stands still while the operator pauses
        k = int(round(t_session / self.dt_sensor_s)) if math.isfinite(t_session) else st.last_k
        if st.last_k < 0:
            self.estimator.reset_envs(np.ones(1, dtype=bool), np.array([theta]))
            est_angle, est_vel, est_h = theta, 0.0, 0.0
        else:
            a, v, h = self.estimator.update(np.array([theta]), np.array([frame.motor_torque_nm]), np.array([dp]))
            est_angle, est_vel, est_h = float(a[0]), float(v[0]), float(h[0])
        trip = self.safety.check_sample(frame, est_vel) or self.safety.check_echo(frame, channel.sent)
        if trip is not None:
            if trip.check != "non_finite" and trip.check != "stale":
                self._log_row(log, st, frame, est_angle, est_vel, est_h, drive=0, latency_s=time.perf_counter() - t0,
                              ref_deg=float(reference_angle_deg(frame.time_s, self.env)))
            return trip
        t = frame.time_s
        paused = self.pause.paused
        ref_deg = math.degrees(self.pause.hold_angle_rad) if paused else float(reference_angle_deg(t_session, self.env))
        st.ref_deg = ref_deg
        if st.last_k >= 0 and not paused:
            st.sum_machine += frame.machine_torque_nm
            st.sum_human += frame.human_pd_torque_nm
            st.n_sum += 1
        else:
            self.tracker.reset_envs(np.ones(1, dtype=bool), np.array([math.degrees(theta)]), np.array([ref_deg]))
        if self.mmae is not None and not paused:
            self._update_posterior(st, dp)
        decided = False
        decision_index = k // self.decision_every
        if decision_index > st.decision_index:
            st.decision_index = decision_index
            shown = st.indicator
            self._decide(st, math.degrees(theta), ref_deg, est_angle, est_vel, est_h)
            decided = True
            if self.streams is not None:
                self._publish_decision(st, shown, est_vel, t)
        st.last_k, st.last_seq, st.last_time_s = k, frame.seq, t
        st.last_angle_deg = math.degrees(theta)
        ref_rate, ref_acceleration = reference_sine_rates(t_session, self._amp_rad, self.env.frequency_hz)
        proposal = op.hold_proposal(self.pause, frame.seq, t, st.machine_action) if paused else CommandProposal(
            sensor_seq_ack=frame.seq, indicator=st.indicator, machine_index=st.machine_action,
            human_index=st.human_index, ref_time_s=t, ref_angle_rad=math.radians(ref_deg),
            ref_velocity_rad_s=ref_rate, ref_acceleration_rad_s2=ref_acceleration)
        sent = channel.send(proposal)
        latency = time.perf_counter() - t0
        st.step.append(latency)
        if decided:
            st.decision_step.append(latency)
        self._log_row(log, st, frame, est_angle, est_vel, est_h, drive=int(sent.enable), latency_s=latency,
                      ref_deg=ref_deg)
        unread = st.queued_samples + link.unread_bytes() / (proto.SENSOR_FRAME_BYTES + link.tag_bytes)
        return self.safety.check_backlog(unread)

    def _update_posterior(self, st: "_SessionState", dp_n: float) -> None:
        """The MMAE posterior after this sample: the first sample starts at the prior; each later one
        updates with the indicator shown over the sensor interval just ended and the measured ``dp``."""
        if st.probabilities is None:
            self.mmae.reset(1)
            st.probabilities = self.mmae.probabilities[0].copy()
        else:
            st.probabilities = self.mmae.update(np.array([float(st.indicator)]), np.array([dp_n]))[0].copy()

    def _decide(self, st: "_SessionState", theta_meas_deg: float, ref_deg: float, est_angle: float,
                est_vel: float, est_h: float) -> None:
        """One decision of both agents, observing exactly as :class:`rl.simulator.BatchedRehabSim` does."""
        if st.n_decisions > 0:
            self.tracker.push(np.array([theta_meas_deg]), np.array([ref_deg]), np.array([float(st.indicator)]))
        mean_m = st.sum_machine / st.n_sum if st.n_sum else 0.0
        mean_h = st.sum_human / st.n_sum if st.n_sum else 0.0
        obs_h, obs_m = self.tracker.observations(
            reference_deg=np.array([ref_deg]), angle_deg=np.array([math.degrees(est_angle)]),
            velocity_deg_s=np.array([math.degrees(est_vel)]), human_torque_nm=np.array([mean_h + est_h]),
            machine_torque_nm=np.array([mean_m]), prev_indicator=np.array([float(st.indicator)]),
            prev_machine_action=np.array([float(st.machine_action)]),
            probabilities=None if self.mmae is None else st.probabilities[None, :])
        # the indicator level the policy asks for takes effect only after the minimum hold of the
        # level on show (EnvConfig.human_min_hold_s), exactly as in training
        a_h = int(self.tracker.shown_human_action(np.array([int(self.human_actor.act(obs_h[0]))]))[0])
        a_m = int(self.machine_actor.act(obs_m[0]))
        st.human_action = a_h
        st.indicator = INDICATOR_LEVELS[a_h]
        st.human_index = self.indicator_pd_index[a_h]
        st.machine_action = a_m
        st.sum_machine = st.sum_human = 0.0
        st.n_sum = 0
        st.n_decisions += 1

    def _log_row(self, log: SessionLogWriter, st: "_SessionState", frame: proto.SensorFrame, est_angle: float,
                 est_vel: float, est_h: float, *, drive: int, latency_s: float, ref_deg: float) -> None:
        """The sample's row of the session log and (with ``config.lsl``) its ``dammrl-pedal`` sample, stamped alike."""
        angle_deg, vel_deg = math.degrees(frame.angle_rad), math.degrees(est_vel)
        log.append((frame.time_s, ref_deg, angle_deg, frame.motor_torque_nm,
                    frame.front_pressure_n, frame.back_pressure_n, frame.indicator, st.human_action,
                    st.machine_action, frame.machine_torque_nm, frame.human_pd_torque_nm, math.degrees(est_angle),
                    vel_deg, est_h, frame.seq, frame.status, drive, latency_s * 1e6, st.lsl_time_s))
        if self.streams is not None:
            self.streams.push_pedal((frame.time_s, ref_deg, angle_deg, vel_deg, frame.motor_torque_nm,
                                     frame.front_pressure_n, frame.back_pressure_n,
                                     frame.front_pressure_n - frame.back_pressure_n, est_h), st.lsl_time_s)

    def _publish_decision(self, st: "_SessionState", shown_before: int, est_vel: float, time_s: float) -> None:
        """The decision on ``dammrl-decisions``, and an ``indicator`` marker when the level shown changed.

        The reward is the one of the decision period that ended at this sample (the windows after
        this decision's push, as :meth:`rl.simulator.BatchedRehabSim.step` rewards a step); at the
        first decision, that of the windows as reset (filled with the first sample).
        """
        reward, (r_m, r_c, r_e) = self.tracker.reward(np.array([math.degrees(est_vel)]))
        self.streams.push_decision((float(st.indicator), float(st.machine_action), float(r_m[0]), float(r_c[0]),
                                    float(r_e[0]), float(reward[0])), st.lsl_time_s)
        if st.indicator != shown_before:
            self.streams.marker("indicator", st.lsl_time_s, indicator=st.indicator, previous=shown_before,
                                robot_time_s=time_s)

"""Metrics of a sub-controller on an identified plant (Procedure Step 0: bank design).

Machine PID sub-controllers close the 1 kHz servo loop on the pedal, exactly as
:mod:`rl.simulator` runs it (the controller of :class:`submodels.controllers.ControllerBank` on the
encoder angle, the exact ZOH pedal of :meth:`PedalParams.discrete`)::

    L(z) = C_i(z) P(z),   T(z) = L / (1 + L)

and are measured by

* gain and phase margins of ``L`` (:func:`loop_margins`, checked against ``ct.stability_margins``),
* closed-loop bandwidth (-3 dB of ``T`` below its DC gain),
* step overshoot, rise and settling time of ``T`` (``ct.step_info`` on a response long enough
  to settle), and the same read off a simulation with the bank itself,
* tracking ISE ``int e^2 dt`` [rad^2 s] and peak motor torque on the exercise trajectory,
  simulated with the bank (saturation, anti-windup) and the pedal (stops), the subject passive.

Human PD sub-controllers are driven by the subject's pressure difference; the biofeedback
sub-model sits in their path (the loop the subject acts through)::

    tau_eff(z) / v(z) = (C_j(z) / dp_max + r) G_h(z) z^-d

(motor drive ``PD_j(dp / dp_max)`` plus the direct torque ``r dp``), measured by its static torque
at the PD's indicator level, step overshoot / settling / peak torque, bandwidth and the torque
noise the subject's force variability and the pressure sensors put through the PD. The path is
open: the indicator is the agent's action, so it has no stability margins of its own (reported
as ``None``), and the pedal's tracking loop is the machine's.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Sequence

import control as ct
import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.signal

from submodels.controllers import ControllerBank, PIDGains
from submodels.errors import ConfigError
from submodels.plant import PedalParams, apply_stops
from submodels.subject import SubjectModel

#: Longest simulated step response [s]: overshoot is decided within it; a settling time beyond it
#: is reported from the transfer function only (``sim_settling_time_s`` is then None).
SIM_STEP_HORIZON_MAX_S = 10.0


@dataclass(frozen=True)
class ExerciseSpec:
    """The exercise and sampling the metrics are computed on (defaults: SPEC section 1).

    Attributes
    ----------
    amplitude_deg, frequency_hz : float
        Reference ``A sin(2 pi f t)`` [deg, Hz].
    duration_s : float
        Trajectory length for the tracking ISE [s].
    dt_s : float
        Servo (sub-controller) sample time [s].
    derivative_time_constant_s : float
        Derivative filter time constant of every sub-controller [s].
    step_amplitude_deg : float
        Size of the simulated reference step used to check overshoot and settling [deg]
        (small, so that the motor stays unsaturated: overshoot is a small-signal specification).
    settling_band : float
        Settling band as a fraction of the final value (0.02: 2 %).
    """

    amplitude_deg: float = 15.0
    frequency_hz: float = 0.2
    duration_s: float = 30.0
    dt_s: float = 1e-3
    derivative_time_constant_s: float = 0.01
    step_amplitude_deg: float = 1.0
    settling_band: float = 0.02

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"must be a finite number > 0, got {v!r}", column=f"exercise.{f.name}")
        if self.settling_band >= 1:
            raise ConfigError("must be < 1", column="exercise.settling_band")

    @property
    def omega_rad_s(self) -> float:
        """Angular frequency of the reference [rad/s]."""
        return 2 * math.pi * self.frequency_hz

    @property
    def amplitude_rad(self) -> float:
        return math.radians(self.amplitude_deg)

    @property
    def n_samples(self) -> int:
        return int(round(self.duration_s / self.dt_s))

    def reference_rad(self) -> np.ndarray:
        """Reference angle at every servo sample ``k dt``, k = 0..n-1 [rad]."""
        t = np.arange(self.n_samples) * self.dt_s
        return self.amplitude_rad * np.sin(self.omega_rad_s * t)

    @classmethod
    def from_env_config(cls, config: Any) -> "ExerciseSpec":
        """Take trajectory, episode length and servo rate from an :class:`rl.simulator.EnvConfig`."""
        return cls(amplitude_deg=config.amplitude_deg, frequency_hz=config.frequency_hz,
                   duration_s=config.episode_s, dt_s=config.dt_plant_s,
                   derivative_time_constant_s=config.derivative_time_constant_s)

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


# ---------------------------------------------------------------------------------------
# Frequency-domain metrics
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Margins:
    """Stability margins of a loop transfer function (python-control's selection rules).

    Attributes
    ----------
    gain_margin_db : float
        ``20 log10(1 / |L|)`` at the phase crossover closest to 0 dB (inf: none).
    phase_margin_deg : float
        ``180 + angle L`` at the gain crossover with the smallest ``|PM|`` (inf: no crossover).
    phase_crossover_rad_s, gain_crossover_rad_s : float
        Frequencies of those crossovers (nan: none) [rad/s].
    stability_margin : float
        Smallest distance of ``L`` to -1 (``1 / max |S|``).
    phase_margins_deg : tuple of float
        The phase margin at every gain crossover.
    """

    gain_margin_db: float
    phase_margin_deg: float
    phase_crossover_rad_s: float
    gain_crossover_rad_s: float
    stability_margin: float
    phase_margins_deg: tuple[float, ...] = ()

    @property
    def min_phase_margin_deg(self) -> float:
        """The worst phase margin over all gain crossovers, as the angle between ``L`` and -1 [deg].

        ``180 - |angle L|`` at each crossover (0..180); whether the loop is stable at all is a
        separate question (closed-loop poles), since a wrapped angle cannot tell a lead of 150 deg
        from a lag of 210 deg.
        """
        return min(180.0 - abs(p + 180.0 if p <= 0 else p - 180.0) for p in self.phase_margins_deg) \
            if self.phase_margins_deg else math.inf


def _freq_grid(sys: ct.LTI, n: int = 20000) -> np.ndarray:
    if sys.isdtime(strict=True):
        nyq = math.pi / sys.dt
        return np.geomspace(1e-4, nyq * (1 - 1e-9), n)
    return np.geomspace(1e-4, 1e5, n)


def _eval(sys: ct.LTI, w: np.ndarray) -> np.ndarray:
    w = np.atleast_1d(np.asarray(w, dtype=float))
    s = np.exp(1j * w * sys.dt) if sys.isdtime(strict=True) else 1j * w
    return np.asarray(sys(s), dtype=complex).reshape(w.shape)


def loop_margins(loop: ct.LTI, omega: np.ndarray | None = None) -> Margins:
    """Gain, phase and stability margins of a SISO loop ``L`` from its frequency response.

    All crossovers are found on a dense logarithmic grid (up to the Nyquist frequency in discrete
    time, where ``L(-1)`` real and negative also counts as a phase crossover) and refined with
    Brent's method; among them the margins are chosen as :func:`control.stability_margins` does.

    Parameters
    ----------
    loop : control.TransferFunction or StateSpace
        Continuous or discrete SISO loop transfer function.
    omega : ndarray, optional
        Frequency grid [rad/s] (default 20000 log-spaced points).

    Returns
    -------
    Margins
    """
    w = _freq_grid(loop) if omega is None else np.asarray(omega, dtype=float)
    resp = _eval(loop, w)
    mag = np.abs(resp)

    def mod(x):
        return float(np.abs(_eval(loop, x))[0]) - 1.0

    def arg(x):
        return float(np.imag(_eval(loop, x))[0])

    # gain crossovers |L| = 1
    wc = []
    for i in np.nonzero(np.diff(np.sign(mag - 1.0)))[0]:
        wc.append(scipy.optimize.brentq(mod, w[i], w[i + 1], xtol=1e-12))
    # phase crossovers: Im L changes sign where Re L < 0
    w180 = []
    im = np.imag(resp)
    for i in np.nonzero(np.diff(np.sign(im)))[0]:
        x = scipy.optimize.brentq(arg, w[i], w[i + 1], xtol=1e-12)
        if np.real(_eval(loop, x))[0] < 0:
            w180.append(x)
    if loop.isdtime(strict=True):
        nyq = math.pi / loop.dt
        l_nyq = complex(np.asarray(loop(-1.0)).reshape(()))
        if abs(l_nyq.imag) < 1e-9 * max(1.0, abs(l_nyq)) and l_nyq.real < 0:
            w180.append(nyq)
    wc = np.array(sorted(wc))
    w180 = np.array(sorted(w180))
    pms = np.remainder(np.angle(_eval(loop, wc), deg=True), 360.0) - 180.0 if wc.size else np.array([])
    if w180.size:
        gms = 1.0 / np.abs(_eval(loop, w180))
        j = int(np.argmin(np.abs(np.log(gms))))
        gm_db, w_gm = 20 * math.log10(gms[j]), float(w180[j])
    else:
        gm_db, w_gm = math.inf, math.nan
    if pms.size:
        j = int(np.argmin(np.abs(pms)))
        pm, w_pm = float(pms[j]), float(wc[j])
    else:
        pm, w_pm = math.inf, math.nan
    sm = float(np.min(np.abs(resp + 1.0)))
    return Margins(gm_db, pm, w_gm, w_pm, sm, tuple(float(p) for p in pms))


def bandwidth_rad_s(sys: ct.LTI, omega: np.ndarray | None = None) -> float:
    """First frequency where ``|T|`` falls 3 dB below its DC gain [rad/s] (inf if it never does).

    Works for discrete systems too (``ct.bandwidth`` is continuous-only in python-control 0.10).
    """
    w = _freq_grid(sys) if omega is None else np.asarray(omega, dtype=float)
    dc = abs(complex(np.asarray(sys(1.0 if sys.isdtime(strict=True) else 0.0)).reshape(())))
    level = dc / math.sqrt(2.0)
    mag = np.abs(_eval(sys, w))
    below = np.nonzero(mag < level)[0]
    if below.size == 0:
        return math.inf
    i = int(below[0])
    if i == 0:
        return float(w[0])
    return float(scipy.optimize.brentq(lambda x: abs(_eval(sys, x)[0]) - level, w[i - 1], w[i], xtol=1e-12))


# ---------------------------------------------------------------------------------------
# Time-domain metrics
# ---------------------------------------------------------------------------------------
def _step_horizon_s(sys: ct.LTI, cap_s: float = 600.0) -> float:
    poles = sys.poles()
    if sys.isdtime(strict=True):
        mags = np.abs(poles)
        mags = mags[(mags > 0) & (mags < 1)]
        slow = -math.log(float(mags.max())) / sys.dt if mags.size else 1.0 / sys.dt
    else:
        re = -np.real(poles)
        re = re[re > 0]
        slow = float(re.min()) if re.size else 1.0
    return float(min(max(10.0 / slow, 1.0), cap_s))


def step_metrics(sys: ct.LTI, settling_band: float = 0.02) -> dict[str, float]:
    """Overshoot [%], rise time [s] (10-90 %), settling time [s], peak, final value of a unit step.

    The response runs ten times the slowest closed-loop time constant (at most 600 s) and is
    passed to ``ct.step_info`` with the exact DC gain as the final value.
    """
    t_end = _step_horizon_s(sys)
    if sys.isdtime(strict=True):
        t = np.arange(0.0, t_end + sys.dt / 2, sys.dt)
        tf = ct.tf(sys)
        num, den = (np.atleast_1d(np.squeeze(v)) for v in (tf.num[0][0], tf.den[0][0]))
        y = scipy.signal.lfilter(num, den, np.ones(t.size))          # direct form, C speed
        dc = float(np.real(np.asarray(sys(1.0)).reshape(())))
    else:
        t = np.linspace(0.0, t_end, 20001)
        y = ct.step_response(sys, t).outputs
        dc = float(np.real(np.asarray(sys(0.0)).reshape(())))
    info = _step_info(t, y, dc, settling_band)
    return {"overshoot_percent": info["overshoot_percent"], "rise_time_s": info["rise_time_s"],
            "settling_time_s": info["settling_time_s"], "peak": info["peak"], "final_value": dc,
            "horizon_s": float(t[-1])}


def _step_info(t: np.ndarray, y: np.ndarray, final: float, settling_band: float) -> dict[str, float]:
    """``ct.step_info`` on a response, with a direct computation where it fails.

    python-control 0.10 raises ``IndexError`` when a response never reaches the rise-time
    limits within the horizon; then overshoot is ``100 max(y - yf, 0) / |yf|``, the rise time
    nan, and the settling time the last time ``|y - yf| > band |yf|`` (nan if still outside).
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    try:
        info = ct.step_info(y, timepts=t, final_output=final, SettlingTimeThreshold=settling_band)
        return {"overshoot_percent": float(info["Overshoot"]), "rise_time_s": float(info["RiseTime"]),
                "settling_time_s": float(info["SettlingTime"]), "peak": float(info["Peak"])}
    except (IndexError, ValueError):
        scale = abs(final) if final != 0 else 1.0
        over = max(float(np.max(y) - final), 0.0) / scale * 100.0 if final >= 0 else \
            max(float(final - np.min(y)), 0.0) / scale * 100.0
        outside = np.nonzero(np.abs(y - final) > settling_band * scale)[0]
        if outside.size == 0:
            settle = 0.0
        elif outside[-1] + 1 < t.size:
            settle = float(t[outside[-1] + 1] - t[0])
        else:
            settle = math.nan
        return {"overshoot_percent": over, "rise_time_s": math.nan, "settling_time_s": settle,
                "peak": float(np.max(np.abs(y)))}


def response_metrics(t: np.ndarray, y: np.ndarray, final: float, settling_band: float = 0.02) -> dict[str, float]:
    """Overshoot [%] and settling time [s] read off a simulated step response ``y(t)``."""
    info = _step_info(t, y, final, settling_band)
    return {"overshoot_percent": info["overshoot_percent"], "settling_time_s": info["settling_time_s"],
            "rise_time_s": info["rise_time_s"]}


# ---------------------------------------------------------------------------------------
# Loops
# ---------------------------------------------------------------------------------------
def pedal_tf(plant: PedalParams, dt_s: float) -> ct.TransferFunction:
    """Discrete transfer function angle [rad] / torque [N m] of the pedal (exact ZOH)."""
    ad, bd = plant.discrete(dt_s)
    return ct.ss2tf(ct.ss(ad, bd, np.array([[1.0, 0.0]]), np.zeros((1, 1)), dt_s))


def controller_tf(gains: PIDGains, spec: ExerciseSpec) -> ct.TransferFunction:
    """``C(z)`` of one sub-controller exactly as :class:`ControllerBank` implements it."""
    bank = ControllerBank([gains], spec.dt_s, derivative_time_constant_s=spec.derivative_time_constant_s)
    return bank.transfer_function(0)


def machine_loop(gains: PIDGains, plant: PedalParams, spec: ExerciseSpec
                 ) -> tuple[ct.TransferFunction, ct.TransferFunction]:
    """``(L, T)``: loop and complementary sensitivity of a machine PID on the pedal."""
    loop = controller_tf(gains, spec) * pedal_tf(plant, spec.dt_s)      # no minreal: slow PI zeros matter
    return loop, ct.feedback(loop, 1)


def exercise_torque_nm(plant: PedalParams, spec: ExerciseSpec) -> float:
    """Peak torque that drives the pedal exactly along the exercise sine, ``A |P^-1(e^{jw dt})|`` [N m]."""
    p = _eval(pedal_tf(plant, spec.dt_s), np.array([spec.omega_rad_s]))[0]
    return float(spec.amplitude_rad / abs(p))


def simulate_machine_loops(gains: Sequence[PIDGains], plant: PedalParams, spec: ExerciseSpec,
                           reference_rad: np.ndarray, *, saturate: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop simulation of several machine PIDs at once (one loop each, subject passive).

    Same per-sample order as :mod:`rl.simulator`: the controller reads the angle at the start of the
    sample, its (saturated) torque is held over the sample, the pedal advances by its exact ZOH
    step and the stops apply.

    Returns
    -------
    angle_rad : ndarray (T, n)
        Angle at the start of each sample.
    torque_nm : ndarray (T, n)
        Motor torque over each sample.
    """
    n = len(gains)
    bank = ControllerBank(list(gains), spec.dt_s, derivative_time_constant_s=spec.derivative_time_constant_s,
                          output_limit=plant.torque_limit_nm if saturate else None)
    bank.reset(n, np.arange(n))
    ad, bd = plant.discrete(spec.dt_s)
    lo, hi = plant.angle_limits_rad
    theta = np.zeros(n)
    omega = np.zeros(n)
    r = np.asarray(reference_rad, dtype=float)
    angles = np.empty((r.size, n))
    torques = np.empty((r.size, n))
    for k in range(r.size):
        angles[k] = theta
        u = bank.step(r[k] - theta)
        torques[k] = u
        if not plant.is_linear:
            u = u - plant.nonlinear_torque_nm(theta, omega)
        theta, omega = (ad[0, 0] * theta + ad[0, 1] * omega + bd[0, 0] * u,
                        ad[1, 0] * theta + ad[1, 1] * omega + bd[1, 0] * u)
        theta, omega, _ = apply_stops(theta, omega, lo, hi)
    return angles, torques


# ---------------------------------------------------------------------------------------
# Result objects
# ---------------------------------------------------------------------------------------
@dataclass
class ControllerMetrics:
    """Metrics of one sub-controller (fields that do not apply are ``None``).

    Attributes
    ----------
    kind : str
        ``"machine_pid"`` or ``"human_pd"``.
    gains : PIDGains
    stable : bool
        Closed loop (machine) or path (human) stable.
    gain_margin_db, phase_margin_deg, gain_crossover_rad_s : float or None
        Loop margins (machine PID only).
    bandwidth_hz : float
        -3 dB bandwidth of ``T`` (machine) or of the torque path (human) [Hz].
    overshoot_percent, rise_time_s, settling_time_s : float
        Unit-step metrics of the linear transfer function (``ct.step_info``).
    sim_overshoot_percent, sim_settling_time_s : float or None
        The same read off a simulation with :class:`ControllerBank` (machine PID only).
    tracking_ise_rad2_s : float or None
        ``int (r - theta)^2 dt`` on the exercise trajectory [rad^2 s] (machine PID only).
    tracking_rms_deg : float or None
        RMS tracking error on the exercise trajectory [deg].
    peak_torque_nm : float
        Machine: peak motor torque on the exercise trajectory; human: peak effective torque of
        a step to the PD's indicator level [N m].
    static_torque_nm : float or None
        Human PD: steady torque on the pedal at its indicator level, drive plus direct [N m].
    drive_torque_nm : float or None
        Human PD: steady motor drive ``Kp K |v| / dp_max`` at its indicator level [N m].
    indicator_level : int or None
        Human PD: the ``|v|`` it serves.
    noise_torque_std_nm : float or None
        Human PD: torque standard deviation from force variability and pressure noise [N m].
    """

    kind: str
    gains: PIDGains
    stable: bool
    bandwidth_hz: float
    overshoot_percent: float
    rise_time_s: float
    settling_time_s: float
    peak_torque_nm: float
    gain_margin_db: float | None = None
    phase_margin_deg: float | None = None
    gain_crossover_rad_s: float | None = None
    min_phase_margin_deg: float | None = None
    sim_overshoot_percent: float | None = None
    sim_settling_time_s: float | None = None
    tracking_ise_rad2_s: float | None = None
    tracking_rms_deg: float | None = None
    static_torque_nm: float | None = None
    drive_torque_nm: float | None = None
    indicator_level: int | None = None
    noise_torque_std_nm: float | None = None

    def to_dict(self) -> dict[str, Any]:
        def clean(v):
            if isinstance(v, float) and not math.isfinite(v):
                return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
            return v

        out = {k: clean(v) for k, v in dataclasses.asdict(self).items() if k != "gains"}
        out["gains"] = self.gains.to_dict()
        return out

    def meets(self, *, phase_margin_min_deg: float, overshoot_max_percent: float, torque_limit_nm: float,
              tolerance: float = 1e-6) -> dict[str, bool]:
        """Which design constraints hold (simulated overshoot and torque, python-control margins)."""
        pm = self.min_phase_margin_deg if self.min_phase_margin_deg is not None else -math.inf
        os_sim = self.sim_overshoot_percent if self.sim_overshoot_percent is not None else self.overshoot_percent
        return {"stable": bool(self.stable),
                "phase_margin": bool(pm >= phase_margin_min_deg - tolerance),
                "overshoot": bool(max(self.overshoot_percent, os_sim) <= overshoot_max_percent + tolerance),
                "torque": bool(self.peak_torque_nm <= torque_limit_nm + tolerance)}


def machine_pid_metrics(gains: Sequence[PIDGains], plant: PedalParams, spec: ExerciseSpec | None = None
                        ) -> list[ControllerMetrics]:
    """Metrics of machine PID sub-controllers on ``plant`` (see module doc); simulations batched."""
    spec = spec or ExerciseSpec()
    gains = list(gains)
    ref = spec.reference_rad()
    angles, torques = simulate_machine_loops(gains, plant, spec, ref, saturate=True)
    err = ref[:, None] - angles
    ise = spec.dt_s * np.sum(err ** 2, axis=0)
    rms_deg = np.degrees(np.sqrt(np.mean(err ** 2, axis=0)))
    peak = np.max(np.abs(torques), axis=0)
    out = []
    # simulated small step, unsaturated (overshoot is a small-signal specification)
    step_t = []
    for g in gains:
        _, t_cl = machine_loop(g, plant, spec)
        step_t.append(_step_horizon_s(t_cl, cap_s=SIM_STEP_HORIZON_MAX_S))
    n_step = int(round(max(step_t) / spec.dt_s)) + 1
    a_step = math.radians(spec.step_amplitude_deg)
    # the step is a small-signal check on the linear part (friction and gravity would move the
    # equilibrium the step starts from)
    linear = dataclasses.replace(plant, coulomb_friction_nm=0.0, gravity_torque_nm=0.0)
    s_angles, _ = simulate_machine_loops(gains, linear, spec, np.full(n_step, a_step), saturate=False)
    t_step = np.arange(n_step) * spec.dt_s
    for i, g in enumerate(gains):
        loop, t_cl = machine_loop(g, plant, spec)
        stable = bool(np.all(np.abs(t_cl.poles()) < 1.0))
        m = loop_margins(loop)
        st = step_metrics(t_cl, spec.settling_band) if stable else {
            "overshoot_percent": math.inf, "rise_time_s": math.nan, "settling_time_s": math.nan}
        # the sample before the step is at rest: the step acts from sample 0, angle responds from 1
        final = a_step * float(np.real(np.asarray(t_cl(1.0)).reshape(()))) if stable else a_step
        sim = response_metrics(t_step, s_angles[:, i], final, spec.settling_band) if stable else {
            "overshoot_percent": math.inf, "settling_time_s": math.nan}
        out.append(ControllerMetrics(
            kind="machine_pid", gains=g, stable=stable, bandwidth_hz=bandwidth_rad_s(t_cl) / (2 * math.pi),
            overshoot_percent=st["overshoot_percent"], rise_time_s=st["rise_time_s"],
            settling_time_s=st["settling_time_s"], peak_torque_nm=float(peak[i]),
            gain_margin_db=m.gain_margin_db, phase_margin_deg=m.phase_margin_deg,
            gain_crossover_rad_s=m.gain_crossover_rad_s, min_phase_margin_deg=m.min_phase_margin_deg,
            sim_overshoot_percent=sim["overshoot_percent"], sim_settling_time_s=sim["settling_time_s"],
            tracking_ise_rad2_s=float(ise[i]), tracking_rms_deg=float(rms_deg[i])))
    return out


def human_torque_path(gains: PIDGains, subject: SubjectModel, spec: ExerciseSpec) -> ct.TransferFunction:
    """Effective human torque per indicator unit ``(C_j / dp_max + r) G_h z^-d`` at the servo rate."""
    bad, bbd, c = subject.biofeedback.discrete(spec.dt_s)
    # minreal removes the FOPDT's unused second state (an exact pole-zero pair at z = 1)
    g_h = ct.minreal(ct.ss2tf(ct.ss(bad, bbd, c, np.zeros((1, 1)), spec.dt_s)), verbose=False)
    d = subject.biofeedback.delay_samples(spec.dt_s)
    delay = ct.tf([1.0], [1.0] + [0.0] * d, spec.dt_s) if d else ct.tf([1.0], [1.0], spec.dt_s)
    drive = controller_tf(gains, spec) * (1.0 / subject.max_pressure_difference_n) + subject.lever_arm_m
    return drive * g_h * delay


def human_pd_metrics(gains: PIDGains, subject: SubjectModel, indicator_level: int,
                     spec: ExerciseSpec | None = None) -> ControllerMetrics:
    """Metrics of a human PD sub-controller with the subject's biofeedback model in its path."""
    spec = spec or ExerciseSpec()
    path = human_torque_path(gains, subject, spec)
    stable = bool(np.all(np.abs(path.poles()) < 1.0))
    st = step_metrics(path, spec.settling_band)
    level = abs(int(indicator_level))
    # noise: subject's force variability (first order, std sigma_h, time constant T_h) and the
    # two pressure sensors' white noise, both through the PD (plus r for the force itself)
    nz = subject.noise
    dt = spec.dt_s
    a_h = math.exp(-dt / nz.human_noise_time_constant_s)
    ar1 = ct.tf([nz.human_noise_n * math.sqrt(1 - a_h * a_h), 0.0], [1.0, -a_h], dt)   # unit white -> h
    pd = controller_tf(gains, spec) * (1.0 / subject.max_pressure_difference_n)

    def h2(sys):
        ss = ct.ss(ct.minreal(sys, verbose=False))
        if ss.nstates == 0:
            return float(abs(ss.D[0, 0]))
        p = scipy.linalg.solve_discrete_lyapunov(ss.A, ss.B @ ss.B.T)
        return float(math.sqrt(max((ss.C @ p @ ss.C.T + ss.D @ ss.D.T)[0, 0], 0.0)))

    var_force = h2((pd + subject.lever_arm_m) * ar1) ** 2
    var_sensor = (math.sqrt(2.0) * nz.pressure_noise_n * h2(pd)) ** 2 if nz.pressure_noise_n > 0 else 0.0
    return ControllerMetrics(
        kind="human_pd", gains=gains, stable=stable, bandwidth_hz=bandwidth_rad_s(path) / (2 * math.pi),
        overshoot_percent=st["overshoot_percent"], rise_time_s=st["rise_time_s"],
        settling_time_s=st["settling_time_s"], peak_torque_nm=level * abs(st["peak"]),
        static_torque_nm=level * st["final_value"],
        drive_torque_nm=level * gains.kp * subject.biofeedback.gain_n / subject.max_pressure_difference_n,
        indicator_level=level,
        noise_torque_std_nm=math.sqrt(var_force + var_sensor))

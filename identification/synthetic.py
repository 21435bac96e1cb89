"""Seeded synthetic subjects and their pre-experiment recordings (the bundled ``data/``).

Each recording follows the Step-0 protocol of ``data/README.md``:

1. rest (indicator 0), pedal locked at 0 deg, motor disabled;
2. **biofeedback experiment**: the pedal stays locked, the indicator steps through a random
   sequence of -2..2 held 0.8-2.5 s each, the subject pushes toes/heel (isometric);
3. rest, then the pedal is released;
4. **plant experiment**: indicator 0, the subject relaxed, the motor applies an open-loop
   multilevel random torque (levels held 10-200 ms, broadband) of amplitude ``k * 0.2 rad``.

Simulation runs at 1 kHz with the shared sub-models (:meth:`FOPDT.simulate` / :meth:`SOPDT.simulate`
for the subject, :meth:`PedalParams.simulate` for the pedal) and is logged at 100 Hz through the
sensor model of :class:`~submodels.subject.SensorNoise`:

* subject force variability: first-order coloured noise (``human_noise_n``, ``human_noise_time_constant_s``)
  added to ``dp``, present also at rest; it acts on the pedal through the lever arm;
* pressures: ``front = rest_front + max(dp, 0)``, ``back = rest_back + max(-dp, 0)``, each plus a sensor
  offset, a linear drift and white noise (``pressure_noise_n``);
* encoder: white noise (``encoder_noise_rad``) then quantisation (``encoder_counts_per_rev``).

The ground truth of every subject is written beside its recording (``NAME.truth.json``).
The parameter choices span SPEC section 1: delays 0.13-0.30 s, lag time constants near 0.09 s
(about 1.8 Hz force bandwidth) with a slow responder, per-subject gains, FOPDT and SOPDT
structures, and the hard cases named in each description. Subject 1 is the paper's reference
subject (the default sub-models of :mod:`submodels`); subject 13 has a biofeedback gain far
above the others (the paper's subject 13, who could not complete setting 2).

Regenerate with ``python -m identification.synthetic --out data/``.
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import io
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from identification.recording import sidecar_path
from submodels.biofeedback import FOPDT, SOPDT, BiofeedbackModel
from submodels.io import atomic_path, jsonable, write_json_atomic
from submodels.plant import PedalParams
from submodels.settings import INDICATOR_LEVELS
from submodels.subject import SensorNoise

DEFAULT_SEED = 20240228  # the paper's ethics approval date, R202402280067
TRUTH_SCHEMA = "dammrl.synthetic-truth/1"


@dataclass(frozen=True)
class Protocol:
    """Timing and excitation of one synthetic recording (SI units).

    Attributes
    ----------
    rest_s : float
        Rest before the biofeedback experiment [s].
    biofeedback_s : float
        Length of the indicator sequence [s].
    gap_s : float
        Rest between the experiments (the pedal is released at its end) [s].
    plant_s : float
        Length of the torque excitation [s].
    tail_s : float
        Rest after the excitation [s].
    hold_range_s : (float, float)
        Range of the indicator hold times [s].
    torque_hold_range_s : (float, float)
        Range of the excitation level hold times [s].
    angle_amplitude_rad : float
        Excitation amplitude as a static angle: torque amplitude ``= k * angle_amplitude_rad``.
    fast_dt_s, log_dt_s : float
        Simulation (1 kHz) and logging (100 Hz) sample times [s].
    """

    rest_s: float = 2.0
    biofeedback_s: float = 42.0
    gap_s: float = 3.0
    plant_s: float = 20.0
    tail_s: float = 0.5
    hold_range_s: tuple[float, float] = (0.8, 2.5)
    torque_hold_range_s: tuple[float, float] = (0.01, 0.2)
    angle_amplitude_rad: float = 0.2
    fast_dt_s: float = 0.001
    log_dt_s: float = 0.01

    @property
    def duration_s(self) -> float:
        return self.rest_s + self.biofeedback_s + self.gap_s + self.plant_s + self.tail_s


@dataclass(frozen=True)
class SyntheticSubject:
    """Ground truth of one synthetic subject.

    Attributes
    ----------
    subject : str
    description : str
        What makes this subject typical or hard.
    biofeedback : FOPDT or SOPDT
    plant : PedalParams
    noise : SensorNoise
    lever_arm_m, max_pressure_difference_n : float
        Calibration written to the sidecar.
    rest_front_n, rest_back_n : float
        Resting loads of the foot on the sensors [N].
    drift_n_per_s : (float, float) or None
        Front and back sensor drift rates [N/s]; None draws them from ``noise.pressure_drift_n_per_s``.
    offset_n : (float, float) or None
        Front and back sensor zero errors [N]; None draws them uniformly in +-2 N.
    """

    subject: str
    description: str
    biofeedback: BiofeedbackModel
    plant: PedalParams = field(default_factory=PedalParams)
    noise: SensorNoise = field(default_factory=SensorNoise)
    lever_arm_m: float = 0.1
    max_pressure_difference_n: float = 50.0
    rest_front_n: float = 30.0
    rest_back_n: float = 35.0
    drift_n_per_s: tuple[float, float] | None = None
    offset_n: tuple[float, float] | None = None


def _plant(j: float, b: float, k: float) -> PedalParams:
    return PedalParams(inertia_kg_m2=j, damping_nm_s_per_rad=b, stiffness_nm_per_rad=k)


#: The bundled study: 13 subjects like the paper's (parameters stated here are the ground truth).
SUBJECTS: tuple[SyntheticSubject, ...] = (
    SyntheticSubject("subject01", "reference subject (paper's subject 1; the submodels defaults): FOPDT, "
                     "typical delay and bandwidth", FOPDT(20.0, 0.09, 0.19), _plant(0.05, 2.0, 10.0)),
    SyntheticSubject("subject02", "typical, second-order response with mild overshoot",
                     SOPDT(18.0, 12.0, 0.55, 0.15), _plant(0.048, 1.8, 12.0)),
    SyntheticSubject("subject03", "fast responder, short delay", FOPDT(24.0, 0.07, 0.13), _plant(0.052, 2.2, 9.0)),
    SyntheticSubject("subject04", "second order, well damped, long-ish delay",
                     SOPDT(15.0, 9.0, 0.7, 0.22), _plant(0.055, 2.4, 14.0)),
    SyntheticSubject("subject05", "hard case: slow responder (time constant 0.3 s)", FOPDT(16.0, 0.30, 0.25),
                     _plant(0.05, 1.6, 8.0)),
    SyntheticSubject("subject06", "hard case: long delay (0.3 s, upper end of the visual reaction range)",
                     FOPDT(20.0, 0.10, 0.30), _plant(0.047, 2.0, 11.0)),
    SyntheticSubject("subject07", "hard case: strong pressure-sensor drift (0.25 / -0.15 N/s) and offsets",
                     SOPDT(22.0, 14.0, 0.5, 0.17), _plant(0.05, 2.1, 10.0),
                     drift_n_per_s=(0.25, -0.15), offset_n=(4.0, -3.0)),
    SyntheticSubject("subject08", "hard case: high noise (force variability 5 N, pressure noise 1.5 N, "
                     "encoder noise 1e-3 rad)", FOPDT(19.0, 0.085, 0.20), _plant(0.05, 2.0, 10.0),
                     noise=SensorNoise(encoder_noise_rad=1e-3, pressure_noise_n=1.5, human_noise_n=5.0)),
    SyntheticSubject("subject09", "weak, underdamped second-order response", SOPDT(12.0, 8.0, 0.45, 0.24),
                     _plant(0.053, 2.6, 7.0)),
    SyntheticSubject("subject10", "strong, slightly slow", FOPDT(27.0, 0.12, 0.16), _plant(0.058, 2.3, 16.0)),
    SyntheticSubject("subject11", "second order with a stiff ankle (k = 25 N m/rad)", SOPDT(21.0, 11.0, 0.6, 0.19),
                     _plant(0.05, 2.5, 25.0)),
    SyntheticSubject("subject12", "weak and late (high level of incapacity)", FOPDT(10.0, 0.15, 0.28),
                     _plant(0.045, 1.4, 6.0)),
    SyntheticSubject("subject13", "much stronger biofeedback reaction than typical (paper's subject 13): "
                     "gain 48 N per indicator unit, 2 units exceed dp_max", FOPDT(48.0, 0.08, 0.14),
                     _plant(0.05, 2.0, 10.0)),
)


def subject_by_name(name: str) -> SyntheticSubject:
    for s in SUBJECTS:
        if s.subject == name:
            return s
    raise KeyError(name)


@dataclass
class SyntheticRecording:
    """Logged columns, sidecar metadata and ground truth of one synthetic recording."""

    columns: dict[str, np.ndarray]
    sidecar: dict[str, Any]
    truth: dict[str, Any]


def indicator_sequence(n_log: int, rng: np.random.Generator, protocol: Protocol) -> np.ndarray:
    """Random indicator levels in -2..2 held ``hold_range_s``; consecutive levels differ; ends at rest.

    The Step-0 biofeedback schedule, one value per logging sample (``protocol.log_dt_s``): the
    bundled recordings and ``workbench pre-experiment`` on a robot both draw it here.
    """
    levels = np.array(INDICATOR_LEVELS)
    out = np.zeros(n_log)
    i = 0
    prev = 0
    lo, hi = (int(round(x / protocol.log_dt_s)) for x in protocol.hold_range_s)
    while i < n_log:
        choices = levels[levels != prev]
        prev = int(rng.choice(choices))
        h = int(rng.integers(lo, hi + 1))
        out[i:i + h] = prev
        i += h
    out[-int(round(1.0 / protocol.log_dt_s)):] = 0  # end at rest (the response settles)
    return out


def torque_sequence(n_log: int, amplitude_nm: float, rng: np.random.Generator, protocol: Protocol) -> np.ndarray:
    """Open-loop multilevel random torque [N m], uniform in +-``amplitude_nm``, each level held
    ``torque_hold_range_s``: the Step-0 plant excitation, one value per logging sample."""
    out = np.zeros(n_log)
    lo, hi = (max(1, int(round(x / protocol.log_dt_s))) for x in protocol.torque_hold_range_s)
    i = 0
    while i < n_log:
        h = int(rng.integers(lo, hi + 1))
        out[i:i + h] = rng.uniform(-amplitude_nm, amplitude_nm)
        i += h
    return out


def _coloured_noise(n: int, std: float, tau_s: float, dt_s: float, rng: np.random.Generator) -> np.ndarray:
    """Stationary first-order (AR(1)) noise with standard deviation ``std`` and correlation time ``tau_s``."""

    import scipy.signal

    a = math.exp(-dt_s / tau_s)
    w = rng.normal(0.0, std * math.sqrt(1 - a * a), n)
    x0 = rng.normal(0.0, std)
    y, _ = scipy.signal.lfilter([1.0], [1.0, -a], w, zi=[a * x0])
    return y


def generate_recording(subject: SyntheticSubject, rng: np.random.Generator,
                       protocol: Protocol = Protocol()) -> SyntheticRecording:
    """Simulate one Step-0 recording of ``subject`` (seeded by ``rng``; see the module docstring)."""
    p = protocol
    ratio = int(round(p.log_dt_s / p.fast_dt_s))
    n_log = int(round(p.duration_s / p.log_dt_s))
    n_fast = n_log * ratio
    i_bio0 = int(round(p.rest_s / p.log_dt_s))
    i_bio1 = i_bio0 + int(round(p.biofeedback_s / p.log_dt_s))
    i_pl0 = i_bio1 + int(round(p.gap_s / p.log_dt_s))
    i_pl1 = i_pl0 + int(round(p.plant_s / p.log_dt_s))
    # -- schedules at the logging rate (held over each 10 ms interval) -------------------
    v = np.zeros(n_log)
    v[i_bio0:i_bio1] = indicator_sequence(i_bio1 - i_bio0, rng, p)
    amp = min(subject.plant.stiffness_nm_per_rad * p.angle_amplitude_rad, 0.5 * subject.plant.torque_limit_nm)
    tau_m = np.zeros(n_log)
    tau_m[i_pl0:i_pl1] = torque_sequence(i_pl1 - i_pl0, amp, rng, p)
    tau_m = np.clip(tau_m, -subject.plant.torque_limit_nm, subject.plant.torque_limit_nm)
    # -- subject: biofeedback sub-model plus force variability, at 1 kHz ----------------
    v_fast = np.repeat(v, ratio)
    nz = subject.noise
    dp = subject.biofeedback.simulate(v_fast, p.fast_dt_s)
    dp = dp + _coloured_noise(n_fast, nz.human_noise_n, nz.human_noise_time_constant_s, p.fast_dt_s, rng)
    front = subject.rest_front_n + np.maximum(dp, 0.0)
    back = subject.rest_back_n + np.maximum(-dp, 0.0)
    subject_torque = subject.lever_arm_m * (front - back)
    # -- pedal: locked until the release, then free under motor + subject torque --------
    angle = np.zeros(n_fast + 1)
    f0 = i_pl0 * ratio
    x = subject.plant.simulate(np.repeat(tau_m, ratio)[f0:] + subject_torque[f0:], p.fast_dt_s,
                               x0=(0.0, 0.0), saturate=False)
    angle[f0:] = x[:, 0]
    # -- sensors, sampled at the logging instants ---------------------------------------
    idx = np.arange(n_log) * ratio
    t = np.arange(n_log) * p.log_dt_s
    offsets = subject.offset_n if subject.offset_n is not None else tuple(rng.uniform(-2.0, 2.0, 2))
    drifts = subject.drift_n_per_s if subject.drift_n_per_s is not None else \
        tuple(rng.normal(0.0, nz.pressure_drift_n_per_s, 2))
    front_meas = front[idx] + offsets[0] + drifts[0] * t + rng.normal(0.0, nz.pressure_noise_n, n_log)
    back_meas = back[idx] + offsets[1] + drifts[1] * t + rng.normal(0.0, nz.pressure_noise_n, n_log)
    q = nz.encoder_quantum_rad
    angle_meas = np.round((angle[idx] + rng.normal(0.0, nz.encoder_noise_rad, n_log)) / q) * q
    columns = {
        "time_s": t,
        "ref_angle_deg": np.zeros(n_log),
        "pedal_angle_deg": np.degrees(angle_meas),
        "motor_torque_nm": tau_m,
        "front_pressure_n": front_meas,
        "back_pressure_n": back_meas,
        "vr_indicator": v,
    }
    sidecar = {
        "subject": subject.subject,
        "notes": f"synthetic recording (identification.synthetic): {subject.description}",
        "calibration": {"max_pressure_difference_n": subject.max_pressure_difference_n,
                        "lever_arm_m": subject.lever_arm_m,
                        "encoder_counts_per_rev": nz.encoder_counts_per_rev},
    }
    truth = {
        "schema": TRUTH_SCHEMA,
        "subject": subject.subject,
        "description": subject.description,
        "biofeedback": subject.biofeedback.to_dict(),
        "plant": {"params": subject.plant.to_dict()},
        "noise": nz.to_dict(),
        "calibration": sidecar["calibration"],
        "pressure_sensors": {"rest_front_n": subject.rest_front_n, "rest_back_n": subject.rest_back_n,
                             "offset_front_n": float(offsets[0]), "offset_back_n": float(offsets[1]),
                             "drift_front_n_per_s": float(drifts[0]), "drift_back_n_per_s": float(drifts[1]),
                             "dp_offset_n": float(subject.rest_front_n - subject.rest_back_n + offsets[0] - offsets[1]),
                             "dp_drift_n_per_s": float(drifts[0] - drifts[1])},
        "segments_s": {"biofeedback": [i_bio0 * p.log_dt_s, i_bio1 * p.log_dt_s],
                       "plant": [i_pl0 * p.log_dt_s, i_pl1 * p.log_dt_s]},
        "protocol": jsonable(dataclasses.asdict(p)),
    }
    return SyntheticRecording(columns=columns, sidecar=sidecar, truth=truth)


#: Printing precision per column, below the sensor resolution (encoder quantum 0.022 deg; the 0.1 N
#: pressure rounding adds 0.03 N rms to 0.5 N of sensor noise); it keeps the bundled data small.
_FORMATS = {"time_s": "%.2f", "ref_angle_deg": "%.3f", "pedal_angle_deg": "%.3f", "motor_torque_nm": "%.3f",
            "front_pressure_n": "%.1f", "back_pressure_n": "%.1f", "vr_indicator": "%d"}


def recording_csv_text(columns: dict[str, np.ndarray]) -> str:
    """CSV text of a recording (header with units, one row per sample)."""
    names = list(columns)
    buf = io.StringIO()
    buf.write(",".join(names) + "\n")
    fmts = [_FORMATS.get(n, "%.6g") for n in names]
    arr = np.column_stack([columns[n] for n in names])
    for row in arr:
        buf.write(",".join(f % (int(x) if f == "%d" else x) for f, x in zip(fmts, row)) + "\n")
    return buf.getvalue().replace(",-0.000,", ",0.000,")


def write_recording(path: str | Path, rec: SyntheticRecording, *, truth: bool = True) -> Path:
    """Write ``NAME.csv`` (or ``NAME.csv.gz``), the sidecar ``NAME.json`` and ``NAME.truth.json`` atomically."""

    path = Path(path)
    text = recording_csv_text(rec.columns).encode("utf-8")
    with atomic_path(path) as tmp:
        if path.name.endswith(".gz"):
            with open(tmp, "wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", mtime=0, filename="") as gz:
                gz.write(text)
        else:
            tmp.write_bytes(text)
    side = sidecar_path(path)
    write_json_atomic(side, rec.sidecar)
    if truth:
        write_json_atomic(side.with_name(side.stem + ".truth.json"), rec.truth)
    return path


#: Subjects recorded in more than one session (fitted jointly): the high-noise subject.
SESSIONS: dict[str, int] = {"subject08": 2}


def generate_dataset(out_dir: str | Path, *, seed: int = DEFAULT_SEED, subjects: Sequence[SyntheticSubject] = SUBJECTS,
                     protocol: Protocol = Protocol(), compress: bool = True,
                     sessions: dict[str, int] | None = None) -> list[Path]:
    """Write the recordings of every subject into ``out_dir``.

    Subject ``i`` (1-based) session 1 uses ``default_rng([seed, i])``, session ``s > 1``
    ``default_rng([seed, i, s])``; files are ``subjectNN.csv.gz`` and ``subjectNN_sessionS.csv.gz``,
    each with its sidecar and ground truth.
    """
    out = Path(out_dir)
    sessions = SESSIONS if sessions is None else sessions
    paths = []
    for i, subj in enumerate(subjects, start=1):
        for session in range(1, sessions.get(subj.subject, 1) + 1):
            key = [seed, i] if session == 1 else [seed, i, session]
            rec = generate_recording(subj, np.random.default_rng(key), protocol)
            rec.sidecar["generator"] = {"module": "identification.synthetic", "seed": key}
            rec.sidecar["session"] = session
            rec.truth["seed"] = key
            rec.truth["session"] = session
            name = subj.subject if session == 1 else f"{subj.subject}_session{session}"
            paths.append(write_recording(out / f"{name}.csv{'.gz' if compress else ''}", rec))
    return paths


def recordings_of(data_dir: str | Path, subject: str) -> list[Path]:
    """The bundled recordings of one subject, session 1 first."""
    d = Path(data_dir)
    found = sorted(p for p in d.iterdir() if p.name.startswith(subject) and
                   (p.name.endswith(".csv.gz") or p.name.endswith(".csv")) and
                   (p.name.split(".")[0] == subject or p.name.split(".")[0].startswith(subject + "_session")))
    return found


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m identification.synthetic",
                                     description="Write the seeded synthetic study (13 subjects) with ground truth.")
    parser.add_argument("--out", default="data", help="output directory (default: data)")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"base seed (default {DEFAULT_SEED})")
    parser.add_argument("--plain", action="store_true", help="write plain .csv instead of .csv.gz")
    args = parser.parse_args(argv)
    for path in generate_dataset(args.out, seed=args.seed, compress=not args.plain):
        print(path, file=sys.stderr)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""A subject's model file: identified biofeedback and plant sub-models plus sensor noise levels.

Schema ``dammrl.submodels/1`` (written by ``workbench identify``, read by simulation, the
Kalman filter and the RL environment)::

    {"schema": "dammrl.submodels/1", "subject": "ID",
     "biofeedback": {"structure": "fopdt" | "sopdt", "params": {...}, "std": {...},
                     "fit_percent": 0.0, "aic": 0.0},
     "candidates": [{the same fields, one per structure tried}],
     "plant": {"params": {"inertia_kg_m2": .., "damping_nm_s_per_rad": .., "stiffness_nm_per_rad": ..},
               "std": {...}, "fit_percent": 0.0},
     "calibration": {"max_pressure_difference_n": 50.0, "lever_arm_m": 0.1},
     "noise": {"encoder_noise_rad": .., "pressure_noise_n": .., ...}}

Only ``schema``, ``subject`` and ``biofeedback`` are required; a missing ``plant`` means the
default pedal (:class:`submodels.plant.PedalParams`), a missing ``noise`` the defaults of
:class:`SensorNoise`. Fit statistics are kept verbatim in :attr:`SubjectModel.fit_info`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from submodels.biofeedback import FOPDT, BiofeedbackModel, biofeedback_from_dict
from submodels.errors import ConfigError, InputError
from submodels.io import is_finite_number, read_json, require_schema, write_json_atomic
from submodels.plant import PedalParams

SCHEMA = "dammrl.submodels/1"


@dataclass(frozen=True)
class SensorNoise:
    """Sensor and human-variability noise levels (standard deviations, SI units).

    Attributes
    ----------
    encoder_counts_per_rev : int
        Encoder resolution after the gearbox [counts/rev] (quantisation ``2 pi / counts``).
    encoder_noise_rad : float
        White noise on the encoder reading [rad].
    pressure_noise_n : float
        White noise on each of the front and back pressure sensors [N].
    pressure_drift_n_per_s : float
        Standard deviation of each pressure sensor's linear drift rate, drawn per episode [N/s].
    human_noise_n : float
        Stationary standard deviation of the subject's force variability on ``dp`` [N]
        (first-order coloured noise, see ``human_noise_time_constant_s``).
    human_noise_time_constant_s : float
        Correlation time of the force variability [s].
    """

    encoder_counts_per_rev: int = 16384
    encoder_noise_rad: float = 2e-4
    pressure_noise_n: float = 0.5
    pressure_drift_n_per_s: float = 0.02
    human_noise_n: float = 2.0
    human_noise_time_constant_s: float = 0.2

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not is_finite_number(v) or v < 0:
                raise ConfigError(f"must be a finite number >= 0, got {v!r}", column=f"noise.{f.name}")
        if self.encoder_counts_per_rev < 1 or self.human_noise_time_constant_s <= 0:
            raise ConfigError("encoder_counts_per_rev must be >= 1 and human_noise_time_constant_s > 0",
                              column="noise")

    @property
    def encoder_quantum_rad(self) -> float:
        """Encoder quantisation step [rad]."""
        return 2 * math.pi / self.encoder_counts_per_rev

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class SubjectModel:
    """Everything the simulation needs to stand in for one subject on one pedal.

    Attributes
    ----------
    subject : str
        Subject identifier.
    biofeedback : FOPDT or SOPDT
        Indicator -> pressure-difference sub-model.
    plant : PedalParams
        Pedal plant.
    max_pressure_difference_n : float
        Calibrated maximum pressure difference ``dp_max`` [N] that normalises the human PD input.
    lever_arm_m : float
        Lever arm ``r`` from the pressure difference to the ankle torque [m].
    noise : SensorNoise
    fit_info : dict
        Identification statistics (std, fit %, AIC, candidates) as written by ``workbench identify``.
    """

    subject: str = "default"
    biofeedback: BiofeedbackModel = field(default_factory=FOPDT)
    plant: PedalParams = field(default_factory=PedalParams)
    max_pressure_difference_n: float = 50.0
    lever_arm_m: float = 0.1
    noise: SensorNoise = field(default_factory=SensorNoise)
    fit_info: Mapping[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        for name in ("max_pressure_difference_n", "lever_arm_m"):
            v = getattr(self, name)
            if not is_finite_number(v) or v <= 0:
                raise ConfigError(f"must be a finite number > 0, got {v!r}", column=f"calibration.{name}")

    # -- serialisation ------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        bio = dict(self.fit_info.get("biofeedback", {}))
        bio.update(self.biofeedback.to_dict())
        out: dict[str, Any] = {"schema": SCHEMA, "subject": self.subject, "biofeedback": bio}
        if "candidates" in self.fit_info:
            out["candidates"] = list(self.fit_info["candidates"])
        plant = dict(self.fit_info.get("plant", {}))
        plant["params"] = self.plant.to_dict()
        out["plant"] = plant
        out["calibration"] = {"max_pressure_difference_n": self.max_pressure_difference_n,
                              "lever_arm_m": self.lever_arm_m}
        out["noise"] = self.noise.to_dict()
        for key, value in self.fit_info.items():
            if key not in ("biofeedback", "plant", "candidates"):
                out.setdefault(key, value)
        return out

    def save(self, path: str | Path) -> Path:
        """Write the model file atomically."""

        return write_json_atomic(path, self.to_dict())

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, where: str | None = None) -> "SubjectModel":
        """Validate a ``dammrl.submodels/1`` mapping; errors name ``where`` and the field."""
        require_schema(data, SCHEMA, "a subject model file", where)
        subject = data.get("subject")
        if not isinstance(subject, str) or not subject:
            raise InputError("'subject' must be a non-empty string", path=where, column="subject")
        if "biofeedback" not in data:
            raise InputError("missing 'biofeedback'", path=where, column="biofeedback")
        bio = biofeedback_from_dict(data["biofeedback"], where=where)
        plant = PedalParams()
        if data.get("plant") is not None:
            params = data["plant"].get("params") if isinstance(data["plant"], Mapping) else None
            if not isinstance(params, Mapping):
                raise InputError("'plant.params' must be an object", path=where, column="plant.params")
            try:
                plant = dataclasses.replace(PedalParams(), **dict(PedalParams.from_dict(params).to_dict()))
            except ConfigError as exc:
                raise ConfigError(exc.reason, path=where, column=f"plant.params.{exc.column}") from None
        cal = data.get("calibration", {}) or {}
        noise_raw = data.get("noise", {}) or {}
        try:
            unknown = set(noise_raw) - {f.name for f in dataclasses.fields(SensorNoise)}
            if unknown:
                raise ConfigError(f"unknown noise field(s) {sorted(unknown)}", column="noise")
            noise = SensorNoise(**noise_raw)
            model = cls(subject=subject, biofeedback=bio, plant=plant,
                        max_pressure_difference_n=cal.get("max_pressure_difference_n", 50.0),
                        lever_arm_m=cal.get("lever_arm_m", 0.1), noise=noise,
                        fit_info={k: v for k, v in data.items()
                                  if k not in ("schema", "subject", "calibration", "noise")})
        except ConfigError as exc:
            raise ConfigError(exc.reason, path=where, column=exc.column) from None
        return model

    @classmethod
    def load(cls, path: str | Path) -> "SubjectModel":
        """Read and validate a model file."""

        return cls.from_dict(read_json(path), where=str(path))


@dataclass(frozen=True)
class ModelFile:
    """A subject model file read and decoded once, for a command that uses it in several steps.

    Attributes
    ----------
    path : Path
        The file (provenance: the steps that use the model name it as their input).
    document : mapping
        Its JSON document as written, with what only a report shows (parameter std, fit statistics).
    model : SubjectModel
        The decoded, validated model.
    """

    path: Path
    document: Mapping[str, Any]
    model: SubjectModel

    @classmethod
    def read(cls, path: str | Path) -> "ModelFile":
        """Read and validate ``path`` (:meth:`SubjectModel.from_dict`'s errors name it)."""
        data = read_json(path)
        return cls(Path(path), data, SubjectModel.from_dict(data, where=str(path)))

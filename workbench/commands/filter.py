"""``workbench filter``: pedal-state estimates of a recording (Kalman filter, optional RTS smoother).

Reads a recording CSV (:func:`identification.recording.load_recording`) and the subject's model
file, runs :func:`submodels.estimation.filter_log` at the recording's sample rate and writes
``time_s, angle_deg, velocity_deg_s, human_torque_nm`` and a standard-deviation column for each
(atomically: a failed run leaves no partial file).
"""

from __future__ import annotations

import argparse

from workbench import exit_codes
from workbench.commands import _options

HELP = "estimate pedal angle, velocity and human torque of a recording (Kalman filter; --smooth: RTS)"

COLUMNS = ("time_s", "angle_deg", "velocity_deg_s", "human_torque_nm",
           "angle_std_deg", "velocity_std_deg_s", "human_torque_std_nm")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="REC.csv", help="recording (CSV, 100 Hz, the project's columns)")
    parser.add_argument("--model", default=None, metavar="MODEL.json",
                        help="subject model file (dammrl.submodels/1): plant, calibration, noise levels; with "
                             "--workspace default the subject's newest")
    parser.add_argument("--out", default=None, metavar="EST.csv",
                        help="output CSV (written atomically), or --workspace DIR --subject ID")
    parser.add_argument("--smooth", action="store_true",
                        help="write the Rauch-Tung-Striebel smoothed estimates (offline) instead of the filtered")
    parser.add_argument("--intensity", type=float, default=None, metavar="Q",
                        help="random-walk intensity of the human torque [N^2 m^2/s] (default 10)")
    parser.add_argument("--fit-intensity", action="store_true",
                        help="estimate the random-walk intensity from this recording by maximum likelihood")
    parser.add_argument("--no-pressure", action="store_true",
                        help="encoder-only disturbance observer (do not fuse the pressure sensors)")
    parser.add_argument("--pressure-bias", action="store_true",
                        help="add the pressure drift/offset states (recommended for recordings)")
    parser.add_argument("--pressure-offset-std", type=float, default=None, metavar="N",
                        help="prior spread of an untared pressure-difference offset [N] (implies --pressure-bias; "
                             "e.g. 2 for the bundled recordings)")
    _options.add_workspace(parser, workspace_help="read the subject's newest model and write the estimates into "
                           "its workspace as estimates/estimates-vNNN.csv")


@_options.locks_output()
def run(args: argparse.Namespace) -> int:
    import dataclasses

    import numpy as np

    from identification.recording import load_recording
    from submodels.errors import InputError
    from submodels.estimation import (
        FilterConfig,
        PedalFilterModel,
        filter_log,
        fit_human_torque_intensity,
    )
    from submodels.io import atomic_path
    from submodels.subject import SubjectModel

    if args.intensity is not None and args.fit_intensity:
        raise InputError("give --intensity or --fit-intensity, not both", column="--intensity")
    if args.intensity is not None and not (args.intensity > 0 and np.isfinite(args.intensity)):
        raise InputError(f"must be a finite number > 0, got {args.intensity!r}", column="--intensity")
    to_workspace = _options.writes_to_workspace(args)
    model_path = _options.input_path(args, "model", "models", "model", ".json", flag="--model", what="subject model")
    subject = SubjectModel.load(model_path)
    rec = load_recording(args.recording,
                         required=("time_s", "pedal_angle_deg", "motor_torque_nm", "front_pressure_n",
                                   "back_pressure_n"))
    dt = rec.dt_s
    extra = {} if args.intensity is None else {"human_torque_intensity_nm2_per_s": args.intensity}
    if args.pressure_offset_std is not None:
        extra["pressure_offset_std_n"] = args.pressure_offset_std
    try:
        cfg = FilterConfig(use_pressure=not args.no_pressure,
                           pressure_bias=args.pressure_bias or args.pressure_offset_std is not None, **extra)
    except InputError as exc:
        raise InputError(exc.reason, column={"filter.pressure_offset_std_n": "--pressure-offset-std",
                                             "filter.pressure_bias": "--no-pressure"}.get(exc.column, exc.column)
                         ) from None
    # the log's torque is held over [t_k, t_k+1): the interval ending at sample k used torque[k - 1]
    torque_in = np.concatenate([[0.0], rec.motor_torque_nm[:-1]])
    angle, dp = rec.angle_rad, rec.pressure_difference_n
    if args.fit_intensity:
        q = fit_human_torque_intensity(subject, dt, angle, torque_in, dp, cfg)
        cfg = dataclasses.replace(cfg, human_torque_intensity_nm2_per_s=q)
        _options.say(args)(f"workbench filter: fitted human-torque intensity {q:.4g} N^2 m^2/s")
    model = PedalFilterModel.from_subject(subject, dt, cfg)
    trace = filter_log(model, angle, torque_in, dp, time_s=rec.time_s)
    if args.smooth:
        sm = trace.smooth()
        x, sd = sm.x, sm.std()
    else:
        x, sd = trace.x_post, trace.std()
    table = np.column_stack([rec.time_s, np.degrees(x[:, 0]), np.degrees(x[:, 1]), x[:, 2],
                             np.degrees(sd[:, 0]), np.degrees(sd[:, 1]), sd[:, 2]])
    if to_workspace:
        ws = _options.workspace(args, create=True)
        params = {"smooth": args.smooth, "filter": dataclasses.asdict(cfg)}
        with ws.new_artifact("estimates", "estimates", ".csv", inputs=[args.recording, model_path],
                             parameters=params, command="workbench filter") as st:
            _write_table(st.path, table)
        out = st.final_path
    else:
        with atomic_path(args.out) as tmp:
            _write_table(tmp, table)
        out = args.out
    print(out)
    return exit_codes.OK


def _write_table(path, table) -> None:
    with open(path, "w", encoding="utf-8", newline="") as fh:
        fh.write(",".join(COLUMNS) + "\n")
        for row in table:
            fh.write(",".join(f"{v:.9g}" for v in row) + "\n")

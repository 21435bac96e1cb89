"""``workbench deploy``: run the exported actors on the robot through the safety layer, logging every sample."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "run the exported actors on a robot (tcp://HOST:PORT) with the safety layer, logging every sample"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", metavar="RUN", help="training run directory (holding actors.json) or an "
                        "actors file (dammrl.actors/1)")
    parser.add_argument("--robot", required=True, metavar="tcp://HOST:PORT", help="the robot's address")
    parser.add_argument("--duration", type=float, default=60.0, metavar="S",
                        help="session length in robot seconds (default 60)")
    parser.add_argument("--log", required=True, metavar="SESSION.csv",
                        help="session log to create (events and summary are written beside it)")
    parser.add_argument("--model", metavar="MODEL.json", help="the subject's model file (default: RUN/subject.json "
                        "if present, else the default subject)")
    parser.add_argument("--limits", metavar="LIMITS.json", help="the patient's safety limits (dammrl.safety/1); "
                        "default: the built-in limits")
    parser.add_argument("--watchdog", type=float, metavar="S", help="link watchdog [s wall] (overrides the limits file)")
    parser.add_argument("--max-backlog", type=float, metavar="S",
                        help="unread sensor data that trips, in robot seconds (overrides the limits file)")
    parser.add_argument("--hmi-port", type=int, metavar="P", help="serve the patient's indicator page on 127.0.0.1:P")
    parser.add_argument("--key-file", metavar="KEY", help="shared session key file (mode 600); default: the "
                        "DAMMRL_ROBOT_KEY environment variable; without a key only a loopback robot is allowed")
    parser.add_argument("--block-rows", type=int, default=10, help="log rows per flushed block (default 10)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing session log")


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from submodels.subject import SubjectModel
    from workbench.robot.protocol import load_session_key
    from workbench.robot.runtime import DeployConfig, DeployRuntime, load_actors
    from workbench.robot.safety import SafetyLimits

    actors, actors_path = load_actors(args.run_dir)
    if args.model:
        subject, subject_note = SubjectModel.load(args.model), f"subject model {args.model}"
    elif Path(args.run_dir).is_dir() and (Path(args.run_dir) / "subject.json").exists():
        path = Path(args.run_dir) / "subject.json"
        subject, subject_note = SubjectModel.load(path), f"subject model {path}"
    else:
        subject, subject_note = SubjectModel(), "default subject (no --model given)"
    limits = SafetyLimits.load(args.limits) if args.limits else SafetyLimits()
    overrides = {}
    if args.watchdog is not None:
        overrides["link_timeout_s"] = args.watchdog
    if args.max_backlog is not None:
        overrides["max_backlog_s"] = args.max_backlog
    if overrides:
        limits = dataclasses.replace(limits, **overrides)
    config = DeployConfig(robot_url=args.robot, duration_s=args.duration, log_path=Path(args.log), limits=limits,
                          block_rows=args.block_rows, overwrite=args.overwrite, hmi_port=args.hmi_port,
                          session_key=load_session_key(args.key_file))
    runtime = DeployRuntime(actors, config, subject=subject, actors_path=str(actors_path))
    runtime.notes.append(subject_note)
    print(f"deploy: {actors_path} (setting {runtime.setting.number}, estimator {runtime.estimator_name}) -> "
          f"{args.robot} for {args.duration:g} s, log {args.log}", flush=True)
    result = runtime.run()
    print(result.report(), flush=True)
    return result.exit_code

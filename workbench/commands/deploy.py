"""``workbench deploy``: run the exported actors on the robot through the safety layer, logging every sample."""

from __future__ import annotations

import argparse
import uuid
from pathlib import Path

from workbench.commands import _options

HELP = "run the exported actors on a robot (tcp://HOST:PORT) with the safety layer, logging every sample"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", metavar="RUN", nargs="?", default=None,
                        help="training run directory (holding actors.json) or an actors file (dammrl.actors/1); "
                             "with --workspace default: the subject's newest run")
    parser.add_argument("--robot", required=True, metavar="tcp://HOST:PORT", help="the robot's address")
    parser.add_argument("--duration", type=float, default=60.0, metavar="S",
                        help="session length in robot seconds (default 60)")
    parser.add_argument("--log", default=None, metavar="SESSION.csv",
                        help="session log to create (events and summary are written beside it), or --workspace "
                             "DIR --subject ID")
    parser.add_argument("--model", metavar="MODEL.json", help="the subject's model file (default: RUN/subject.json "
                        "if present, else the default subject)")
    _options.add_limits(parser, what="the patient's safety limits", schema="dammrl.safety/1",
                        default="the built-in limits")
    parser.add_argument("--watchdog", type=float, metavar="S", help="link watchdog [s wall] (overrides the limits file)")
    parser.add_argument("--max-backlog", type=float, metavar="S",
                        help="unread sensor data that trips, in robot seconds (overrides the limits file)")
    parser.add_argument("--hmi-port", type=int, metavar="P", help="serve the patient's indicator page on 127.0.0.1:P, "
                        "and the operator's page (pause, resume, end; its address with the session's token is "
                        "printed at the start)")
    _options.add_key_file(parser, without="only a loopback robot is allowed")
    parser.add_argument("--block-rows", type=int, default=10, help="log rows per flushed block (default 10)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing session log")
    _options.add_workspace(parser, workspace_help="deploy the subject's newest run (unless RUN) and commit the session "
                           "log with its events and summary to the workspace as sessions/session-vNNN.csv (also "
                           "after a protective stop or Ctrl-C)")
    parser.add_argument("--lsl", action="store_true", help="publish the session over Lab Streaming Layer "
                        "(dammrl-pedal, dammrl-decisions, dammrl-markers; docs/lab.md); needs the extra [lsl]")
    parser.add_argument("--lsl-wait", type=float, default=0.0, metavar="S", help="with --lsl: wait up to S "
                        "seconds for a consumer of every stream (e.g. LabRecorder) before connecting (default 0)")


@_options.locks_output()
def run(args: argparse.Namespace) -> int:
    import dataclasses

    from submodels.subject import SubjectModel
    from workbench.robot.protocol import load_session_key
    from workbench.robot.runtime import DeployConfig, DeployRuntime, load_actors
    from workbench.robot.safety import SafetyLimits

    if args.lsl:
        from workbench.robot.lsl import import_pylsl
        import_pylsl()                  # without the extra [lsl], stop here, before anything else
    to_workspace = _options.writes_to_workspace(args, out="log", flag="--log")
    run_dir = _options.input_path(args, "run_dir", "runs", None, "", flag="RUN", what="training run")
    actors, actors_path = load_actors(run_dir)
    if args.model:
        subject, subject_note = SubjectModel.load(args.model), f"subject model {args.model}"
    elif Path(run_dir).is_dir() and (Path(run_dir) / "subject.json").exists():
        path = Path(run_dir) / "subject.json"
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
    ws = _options.workspace(args, create=True) if to_workspace else None
    log_path = Path(args.log) if ws is None else ws.dir / ".staging" / f"session-{uuid.uuid4().hex[:12]}.csv"
    config = DeployConfig(robot_url=args.robot, duration_s=args.duration, log_path=log_path, limits=limits,
                          block_rows=args.block_rows, overwrite=args.overwrite, hmi_port=args.hmi_port,
                          session_key=load_session_key(args.key_file), lsl=args.lsl, lsl_wait_s=args.lsl_wait)
    runtime = DeployRuntime(actors, config, subject=subject, actors_path=str(actors_path))
    runtime.notes.append(subject_note)
    runtime.announce = lambda message: print(f"deploy: {message}", flush=True)
    print(f"deploy: {actors_path} (setting {runtime.setting.number}, estimator {runtime.estimator_name}) -> "
          f"{args.robot} for {args.duration:g} s, log {log_path}", flush=True)
    if ws is None:
        result = runtime.run()
    else:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        try:
            result = runtime.run()
        finally:
            _commit_session(ws, log_path, actors_path, args)
    print(result.report(), flush=True)
    return result.exit_code


def _commit_session(ws, log_path: Path, actors_path: Path, args: argparse.Namespace) -> None:
    """Import a workspace deployment's log (whatever was logged) with its sidecars as the next session."""
    from workbench.robot.session_log import sidecar_paths

    if not log_path.is_file():
        return
    events, summary, meta = sidecar_paths(log_path)
    sides = {sfx: p for sfx, p in ((".events.jsonl", events), (".summary.json", summary), (".json", meta))
             if p.is_file()}
    final = ws.add_file(log_path, "sessions", "session", sidecars=sides, command="workbench deploy",
                        parameters={"actors": ws.relative(actors_path), "robot": args.robot,
                                    "duration_s": args.duration})
    for p in (log_path, *sides.values()):
        p.unlink(missing_ok=True)
    print(f"deploy: session committed as {final}", flush=True)

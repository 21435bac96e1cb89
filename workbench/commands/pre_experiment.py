"""``workbench pre-experiment``: Procedure Step 0 on a robot (calibration, biofeedback and plant experiments).

Parses and dispatches only; the session is :class:`workbench.robot.preexperiment.PreExperiment`.
"""

from __future__ import annotations

import argparse
import uuid
from pathlib import Path

from workbench import exit_codes
from workbench.commands import _options

HELP = "record Procedure Step 0 on a robot (tcp://HOST:PORT): calibration, biofeedback and plant experiments"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", required=True, metavar="tcp://HOST:PORT", help="the robot's address")
    parser.add_argument("--out", default=None, metavar="REC.csv",
                        help="recording to create (its sidecar REC.json and REC.events.jsonl beside it), or "
                             "--workspace DIR --subject ID")
    parser.add_argument("--limits", metavar="LIMITS.json", help="the patient's safety limits (dammrl.safety/1); "
                        "default: the built-in limits")
    parser.add_argument("--model", metavar="MODEL.json", help="an earlier model of the subject or pedal: its "
                        "lever arm goes into the calibration (default 0.1 m)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the indicator schedule and the excitation "
                        "(default 0)")
    parser.add_argument("--hmi-port", type=int, metavar="P", help="serve the patient's page (what to do and when) "
                        "on 127.0.0.1:P")
    parser.add_argument("--key-file", metavar="KEY", help="shared session key file (mode 600); default: the "
                        "DAMMRL_ROBOT_KEY environment variable; without a key only a loopback robot is allowed")
    parser.add_argument("--lsl", action="store_true", help="stamp every row's lsl_time_s with the Lab Streaming "
                        "Layer clock (the extra [lsl])")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing recording")
    _options.add_workspace(parser, workspace_help="commit the recording with its sidecars to the subject's "
                           "workspace as recordings/rec-vNNN.csv (also what an interrupted one recorded)")


@_options.locks_output()
def run(args: argparse.Namespace) -> int:
    from submodels.subject import SubjectModel
    from workbench.robot.preexperiment import PreExperiment, PreExperimentPlan
    from workbench.robot.protocol import load_session_key
    from workbench.robot.runtime import DeployConfig
    from workbench.robot.safety import SafetyLimits

    to_workspace = _options.writes_to_workspace(args)
    subject = args.subject or (Path(args.out).name.split(".")[0] if args.out else "subject")
    prior = SubjectModel.load(args.model) if args.model else None
    limits = SafetyLimits.load(args.limits) if args.limits else SafetyLimits()
    ws = _options.workspace(args, create=True) if to_workspace else None
    out = Path(args.out) if ws is None else ws.dir / ".staging" / f"rec-{uuid.uuid4().hex[:12]}.csv"
    config = DeployConfig(robot_url=args.robot, duration_s=1.0, log_path=out, limits=limits,
                          overwrite=args.overwrite, hmi_port=args.hmi_port,
                          session_key=load_session_key(args.key_file), lsl=args.lsl)
    session = PreExperiment(config, PreExperimentPlan(seed=args.seed), subject=subject, prior=prior)
    session.announce = lambda message: print(f"pre-experiment: {message}", flush=True)
    print(f"pre-experiment: subject {subject!r} on {args.robot}, recording {out}", flush=True)
    try:
        result = session.run()
    finally:
        final = _commit(ws, out, args) if ws is not None else (out if out.is_file() else None)
    print(result.report(), flush=True)
    if final is not None and result.segments_complete:
        where = f" --workspace {args.workspace} --subject {args.subject}" if ws is not None else \
            f" --out {Path(final).with_name(Path(final).name.split('.')[0] + '.model.json')}"
        print(f"next: workbench identify {final}{where}", flush=True)
    return exit_codes.OK if result.trip is None else exit_codes.PROTECTIVE_STOP


def _commit(ws, out: Path, args: argparse.Namespace) -> Path | None:
    """Import the recording (whatever was recorded) with its sidecars as the subject's next recording."""
    from workbench.robot.session_log import sidecar_paths

    if not out.is_file():
        return None
    events, _, meta = sidecar_paths(out)
    sides = {sfx: p for sfx, p in ((".events.jsonl", events), (".json", meta)) if p.is_file()}
    final = ws.add_file(out, "recordings", "rec", sidecars=sides, command="workbench pre-experiment",
                        parameters={"robot": args.robot, "seed": args.seed})
    for p in (out, *sides.values()):
        p.unlink(missing_ok=True)
    print(f"pre-experiment: recording committed as {final}", flush=True)
    return final

"""``workbench robot-sim``: the simulated robot server (pedal, servo loop, synthetic subject) on loopback.

The robot's own hard limits come from ``--limits LIMITS.toml`` (built-in defaults from the
subject's pedal otherwise); a controller may only tighten them. A protective stop stays latched
until the operator resets it locally: ``kill -USR1 PID`` (the reset button of the simulated robot).
"""

from __future__ import annotations

import argparse
import sys

from workbench.commands import _options

HELP = "serve a simulated robot (pedal, 1 kHz servo, synthetic subject) on 127.0.0.1 over the robot protocol"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", type=int, required=True, help="TCP port (0 picks a free one, printed)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to listen on (default 127.0.0.1; any other needs the session key)")
    parser.add_argument("--limits", metavar="LIMITS.toml",
                        help="the robot's hard limits (dammrl.robot_limits/1, TOML); default: the pedal's stops "
                             "and motor limit, 150 deg/s, 0.25 s watchdog")
    parser.add_argument("--key-file", metavar="KEY", help="shared session key file (mode 600); default: the "
                        "DAMMRL_ROBOT_KEY environment variable, else none (loopback only)")
    parser.add_argument("--model", metavar="MODEL.json", help="subject model file (dammrl.submodels/1); default: "
                        "with --workspace the subject's newest, else the default subject")
    parser.add_argument("--speed", type=float, default=1.0, help="robot time per wall time (default 1 = real time)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the subject and sensor noise (default 0)")
    parser.add_argument("--sessions", type=int, default=None,
                        help="serve this many sessions, then exit (default: until interrupted)")
    parser.add_argument("--link-timeout", type=float, default=None, metavar="S",
                        help="robot-side command watchdog [s wall] (overrides the limits file; default 0.25); a "
                             "controller may only ask for a shorter one")
    parser.add_argument("--strict-timing", action="store_true",
                        help="faster than real time, never wait for a lagging controller (by default the simulated "
                             "clock stays within one sample of the controller's acknowledgements when --speed > 1)")
    parser.add_argument("--fault", action="append", default=[], metavar="KIND@T[:ARG]",
                        help="inject a fault at robot time T [s] (repeatable): stall@T:SECONDS, malformed@T:COUNT, "
                             "garbage@T, oversized@T, nan@T[:FIELD], out_of_order@T:COUNT, freeze@T, deadman@T, "
                             "disconnect@T")
    _options.add_workspace(parser, workspace_help="simulate the subject's newest model from its workspace (unless "
                           "--model)")
    parser.add_argument("--lsl", action="store_true", help="publish the simulated robot's true state over Lab "
                        "Streaming Layer as dammrl-sim-truth (docs/lab.md); needs the extra [lsl]")


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import signal
    import threading

    from submodels.errors import InputError
    from submodels.subject import SubjectModel
    from workbench.robot.protocol import load_session_key
    from workbench.robot.server import Fault, RobotLimits, RobotSimOptions, RobotSimServer

    if args.lsl:
        from workbench.robot.lsl import SimTruthStream, import_pylsl
        import_pylsl()                  # without the extra [lsl], stop here, before anything else
    model = _options.input_path(args, "model", "models", "model", ".json", flag="--model", what="subject model",
                                required=False)
    subject = SubjectModel.load(model) if model else SubjectModel()
    if args.sessions is not None and args.sessions < 1:
        raise InputError("must be >= 1", column="sessions")
    faults = [Fault.parse(spec) for spec in args.fault]
    limits = RobotLimits.load(args.limits, subject.plant) if args.limits else RobotLimits.for_plant(subject.plant)
    if args.link_timeout is not None:
        limits = dataclasses.replace(limits, link_timeout_s=args.link_timeout)
    key = load_session_key(args.key_file)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    options = RobotSimOptions(port=args.port, host=args.host, speed=args.speed, seed=args.seed, faults=faults,
                              sessions=args.sessions, elastic=not args.strict_timing)
    server = RobotSimServer(subject, limits=limits, options=options, key=key, log=log)
    server.bind()
    truth = SimTruthStream(subject=subject.subject, sensor_rate_hz=1.0 / server.sensor_period_s, speed=args.speed,
                           port=server.port) if args.lsl else None
    server.truth = None if truth is None else truth.push
    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGUSR1, lambda *_: server.operator_reset()) if main else None   # the reset button
    print(f"robot-sim: listening on {server.url} (speed {args.speed:g}x, subject {subject.subject!r}, "
          f"{len(faults)} fault(s), {'authenticated' if key else 'no key, loopback only'})", flush=True)
    try:
        return server.serve()
    finally:
        server.stop()
        if truth is not None:
            truth.close()
        if main:
            signal.signal(signal.SIGUSR1, old)

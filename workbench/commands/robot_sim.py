"""``workbench robot-sim``: the simulated robot server (pedal, servo loop, synthetic subject) on loopback."""

from __future__ import annotations

import argparse
import sys

HELP = "serve a simulated robot (pedal, 1 kHz servo, synthetic subject) on 127.0.0.1 over the robot protocol"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", type=int, required=True, help="TCP port on 127.0.0.1 (0 picks a free one, printed)")
    parser.add_argument("--model", metavar="MODEL.json", help="subject model file (dammrl.submodels/1); default: "
                        "the default subject")
    parser.add_argument("--speed", type=float, default=1.0, help="robot time per wall time (default 1 = real time)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the subject and sensor noise (default 0)")
    parser.add_argument("--sessions", type=int, default=None,
                        help="serve this many sessions, then exit (default: until interrupted)")
    parser.add_argument("--link-timeout", type=float, default=0.25, metavar="S",
                        help="robot-side command watchdog [s wall] unless the controller asks for another")
    parser.add_argument("--strict-timing", action="store_true",
                        help="faster than real time, never wait for a lagging controller (by default the simulated "
                             "clock stays within one sample of the controller's acknowledgements when --speed > 1)")
    parser.add_argument("--fault", action="append", default=[], metavar="KIND@T[:ARG]",
                        help="inject a fault at robot time T [s] (repeatable): stall@T:SECONDS, malformed@T:COUNT, "
                             "garbage@T, oversized@T, nan@T[:FIELD], out_of_order@T:COUNT, freeze@T, deadman@T, "
                             "disconnect@T")


def run(args: argparse.Namespace) -> int:
    from submodels.errors import InputError
    from submodels.subject import SubjectModel
    from workbench.robot.server import Fault, RobotSimServer

    subject = SubjectModel.load(args.model) if args.model else SubjectModel()
    if args.sessions is not None and args.sessions < 1:
        raise InputError("must be >= 1", column="sessions")
    faults = [Fault.parse(spec) for spec in args.fault]

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    server = RobotSimServer(subject, port=args.port, speed=args.speed, seed=args.seed, faults=faults,
                            sessions=args.sessions, link_timeout_s=args.link_timeout,
                            elastic=not args.strict_timing, log=log)
    port = server.bind()
    print(f"robot-sim: listening on tcp://127.0.0.1:{port} (speed {args.speed:g}x, subject "
          f"{subject.subject!r}, {len(faults)} fault(s))", flush=True)
    try:
        return server.serve()
    finally:
        server.stop()

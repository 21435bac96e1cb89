"""``workbench robot-sim``: the simulated robot server (pedal, servo loop, synthetic subject) on loopback.

The robot's own hard limits come from ``--limits LIMITS.toml`` (or ``.json``; built-in defaults from the
subject's pedal otherwise); a controller may only tighten them. A protective stop stays latched
until the operator resets it locally: ``kill -USR1 PID`` (the reset button of the simulated robot).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from workbench.commands import _options

HELP = "serve a simulated robot (pedal, 1 kHz servo, synthetic subject) on 127.0.0.1 over the robot protocol"


#: The C++ robot end's simulated robot (built by ``./run`` or ``cmake --build robot-end/build``); the environment
#: variable ``DAMMRL_ROBOT_SIM_CPP`` names another build (``./run test``: the sanitizer build).
CPP_BINARY = Path(os.environ.get("DAMMRL_ROBOT_SIM_CPP") or
                  Path(__file__).resolve().parents[2] / "robot-end" / "build" / "dammrl-robot-sim")
#: Options the C++ end takes as they are (``--workspace`` and ``--lsl`` are the Python end's only).
_CPP_OPTIONS = (("port", "--port"), ("host", "--host"), ("limits", "--limits"), ("key_file", "--key-file"),
                ("model", "--model"), ("speed", "--speed"), ("seed", "--seed"), ("sessions", "--sessions"),
                ("link_timeout", "--link-timeout"), ("trace", "--trace"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--end", choices=("python", "cpp"), default="python",
                        help="which robot end serves: python (the reference, default) or cpp (the C++ robot end, "
                             "robot-end/, docs/robot-end.md)")
    parser.add_argument("--port", type=int, required=True, help="TCP port (0 picks a free one, printed)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to listen on (default 127.0.0.1; any other needs the session key)")
    _options.add_limits(parser, what="the robot's hard limits", schema="dammrl.robot_limits/1",
                        default="the pedal's stops and motor limit, 150 deg/s, 0.25 s watchdog")
    _options.add_key_file(parser, without="loopback only")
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
    parser.add_argument("--trace", metavar="TRACE.jsonl",
                        help="(--end cpp) write the configuration, every command applied with its servo sample, and "
                             "every sample sent, one JSON object a line (a replay checks the C++ servo against Python)")
    _options.add_workspace(parser, workspace_help="simulate the subject's newest model from its workspace (unless "
                           "--model)")
    parser.add_argument("--lsl", action="store_true", help="publish the simulated robot's true state over Lab "
                        "Streaming Layer as dammrl-sim-truth (docs/lab.md); needs the extra [lsl]")


def cpp_argv(args: argparse.Namespace, model: Path | None) -> list[str]:
    """The C++ robot end's command line for these options (the same options, the model resolved)."""
    argv = [str(CPP_BINARY)]
    for name, flag in _CPP_OPTIONS:
        value = str(model) if name == "model" and model else getattr(args, name)
        if value is not None:
            argv += [flag, str(value)]
    if args.strict_timing:
        argv.append("--strict-timing")
    for spec in args.fault:
        argv += ["--fault", spec]
    return argv


def _exec_cpp(args: argparse.Namespace, model: Path | None) -> int:
    from submodels.errors import InputError

    if args.lsl:
        raise InputError("--lsl is served by the Python robot end only (--end python)", column="end")
    if not os.access(CPP_BINARY, os.X_OK):
        raise InputError(f"the C++ robot end is not built ({CPP_BINARY} is missing): run "
                         f"`cmake -S robot-end -B robot-end/build && cmake --build robot-end/build` "
                         f"(or ./run, which builds it where a C++ compiler and CMake are present)", column="end")
    sys.stdout.flush()
    os.execv(str(CPP_BINARY), cpp_argv(args, model))
    return 0          # not reached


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
    if args.end == "cpp":
        return _exec_cpp(args, model)
    if args.trace:
        raise InputError("--trace is written by the C++ robot end only (--end cpp)", column="trace")
    subject = SubjectModel.load(model) if model else SubjectModel()
    if args.sessions is not None and args.sessions < 1:
        raise InputError("must be >= 1", column="sessions")
    faults = [Fault.parse(spec) for spec in args.fault]
    limits = RobotLimits.load(args.limits, subject.plant) if args.limits else RobotLimits.for_plant(subject.plant)
    if args.link_timeout is not None:
        limits = dataclasses.replace(limits, link_timeout_s=args.link_timeout)
    key = load_session_key(args.key_file)

    log = _options.say(args)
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

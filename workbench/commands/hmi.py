"""``workbench hmi``: serve the patient's indicator page standalone (replay or demo).

The live mode is ``workbench deploy --hmi-port P``, where the deployment runtime publishes the
session state; this command serves the same page fed by a session log or by a demo cycle.
"""

from __future__ import annotations

import argparse
import threading

from submodels.errors import InputError
from workbench import exit_codes
from workbench.commands import _options

HELP = "serve the patient's visual indicator page (HMI): replay a session log or run a demo"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to listen on (default 127.0.0.1; 0.0.0.0 serves the page to the network)")
    parser.add_argument("--port", type=int, default=8765, help="TCP port (default 8765; 0 picks a free one)")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--replay", metavar="SESSION.csv",
                      help="replay a session log's vr_indicator, ref_angle_deg and pedal_angle_deg columns")
    mode.add_argument("--demo", action="store_true",
                      help="cycle the indicator through -2..2, with a pause and a protective stop")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="replay speed, session seconds per wall-clock second (default 1)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop serving after S seconds (default: until Ctrl-C)")


def run(args: argparse.Namespace) -> int:
    from workbench.hmi import HmiServer
    from workbench.hmi.sources import read_session_trace, replay, run_demo

    if not args.speed > 0:
        raise InputError(f"--speed must be positive, got {args.speed}")
    if args.duration is not None and not args.duration > 0:
        raise InputError(f"--duration must be positive, got {args.duration}")
    if args.replay is not None and args.demo:  # pragma: no cover - argparse forbids it
        raise InputError("--replay and --demo are exclusive")
    trace = read_session_trace(args.replay) if args.replay is not None else None

    say = _options.say(args, prefix="workbench hmi: ")
    server = HmiServer(host=args.host, port=args.port).start()
    say(f"indicator page at {server.url} (Ctrl-C to stop)")
    stop = threading.Event()
    timer = None
    if args.duration is not None:
        timer = threading.Timer(args.duration, stop.set)
        timer.daemon = True
        timer.start()
    try:
        if args.demo:
            run_demo(server.publish, stop=stop)
        elif trace is not None:
            if replay(server.publish, trace, speed=args.speed, stop=stop):
                say(f"replay of {args.replay} finished; still serving")
            stop.wait()
        else:
            say("no --replay or --demo: the page waits for a session")
            stop.wait()
    except KeyboardInterrupt:
        say("stopped")
    finally:
        if timer is not None:
            timer.cancel()
        server.stop()
    return exit_codes.OK

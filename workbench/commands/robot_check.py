"""``workbench robot-check URL``: the conformance checker of a robot end (``docs/robot-check.md``).

One line per check on stdout, ``PASS``/``FAIL``/``SKIP`` with what was sent and what came back;
exit code 0 when no check failed, :data:`workbench.exit_codes.CHECK_FAILED` otherwise. Before
the first check it says how it drives the robot; a robot whose WELCOME does not name a
simulated robot end is checked only with ``--yes``.
"""

from __future__ import annotations

import argparse
import sys

from workbench.commands import _options

HELP = "check a robot end against the robot protocol dammrl.robot/1 (safe on hardware: drive off, or bench mode)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("url", metavar="URL", nargs="?", help="the robot end, tcp://HOST:PORT")
    _options.add_key_file(parser, without="checks an unkeyed robot, on loopback only")
    parser.add_argument("--mode", choices=("drive-off", "bench"), default="drive-off",
                        help="drive-off (default): every command disables the drive; bench: enabling commands too, "
                             "with zero-gain banks and the torque caps at --bench-torque (the checks of gains, "
                             "references and torque mode need it)")
    parser.add_argument("--bench-torque", type=float, default=1.0, metavar="NM",
                        help="the patient's torque caps in every CONFIGURE sent [N m] (default 1, at most 5)")
    parser.add_argument("--yes", action="store_true",
                        help="check a robot that is not simulated (real hardware: see docs/robot-check.md first)")
    parser.add_argument("--reset-command", metavar="CMD",
                        help="command that resets the robot's latched protective stop (e.g. 'kill -USR1 PID' for "
                             "workbench robot-sim); default: ask the operator on the terminal, or, without one, "
                             "skip the checks that need a reset")
    parser.add_argument("--check", action="append", default=[], metavar="NAME",
                        help="run only this check or group (e.g. frame, limits.torque_max_nm; repeatable; --list "
                             "names them)")
    parser.add_argument("--list", action="store_true", help="list the checks and exit")
    parser.add_argument("--margin", type=float, default=0.3, metavar="S",
                        help="added to every stated time bound before a check fails [s] (default 0.3)")
    parser.add_argument("--timeout", type=float, default=2.0, metavar="S",
                        help="longest wait for an answer the robot owes [s] (default 2)")


def _reset_from(args: argparse.Namespace):
    """The operator's reset: ``--reset-command``, else a prompt on a terminal, else None."""
    import shlex
    import subprocess

    from submodels.errors import InputError

    if args.reset_command:
        argv = shlex.split(args.reset_command)

        def run_command(cause: str) -> None:
            try:
                subprocess.run(argv, check=False, timeout=60)
            except (OSError, subprocess.TimeoutExpired) as exc:
                raise InputError(f"the reset command failed: {exc}", column="--reset-command") from None
        return run_command
    if not (sys.stdin.isatty() and sys.stderr.isatty()):
        return None

    def ask(cause: str) -> None:
        print(f"robot-check: the robot latched a protective stop ({cause}). Operator: reset it at the robot (its "
              f"reset button; workbench robot-sim: kill -USR1 PID), then press Enter.", file=sys.stderr, flush=True)
        sys.stdin.readline()
    return ask


def run(args: argparse.Namespace) -> int:
    from submodels.errors import InputError
    from workbench import exit_codes
    from workbench.robot.check import check_names, is_simulated, run_checks
    from workbench.robot.check_link import CheckOptions
    from workbench.robot.protocol import load_session_key

    if args.list:
        print("\n".join(check_names()))
        return exit_codes.OK
    if args.url is None:
        raise InputError("give the robot's address, tcp://HOST:PORT", column="URL")
    unknown = [c for c in args.check if not any(n == c or n.startswith(c.rstrip(".") + ".") for n in check_names())]
    if unknown:
        raise InputError(f"no such check: {', '.join(unknown)} (--list names them)", column="--check")
    options = CheckOptions(args.url, key=load_session_key(args.key_file), mode=args.mode,
                           bench_torque_nm=args.bench_torque, margin_s=args.margin, timeout_s=args.timeout,
                           only=tuple(args.check), reset=_reset_from(args))
    drive = ("drive off: every command disables the drive" if args.mode == "drive-off" else
             f"bench mode: enabling commands with zero-gain banks, torque caps +-{args.bench_torque:g} N m")
    print(f"robot-check {args.url}: {drive}; {'with' if options.key else 'without'} a session key", flush=True)
    refused = []

    def confirm(welcome) -> bool:
        if is_simulated(welcome) or args.yes:
            print(f"robot-check: robot {str(welcome.get('robot'))[:60]!r} "
                  f"({'simulated' if is_simulated(welcome) else 'not simulated, --yes given'})", flush=True)
            return True
        refused.append(welcome.get("robot"))
        return False

    checker = run_checks(options, lambda line: print(line, flush=True), confirm=confirm)
    if refused:
        print(f"robot-check: robot {str(refused[0])[:60]!r} is not a simulated robot end: read docs/robot-check.md "
              f"(the drive, the enable switch, the reset), then run again with --yes", file=sys.stderr)
        return exit_codes.USAGE
    counts = {k: sum(r.outcome == k for r in checker.results) for k in ("PASS", "FAIL", "SKIP")}
    print(f"robot-check: {counts['PASS']} passed, {counts['FAIL']} failed, {counts['SKIP']} skipped"
          + (f"; failed: {', '.join(r.name for r in checker.failed)}" if checker.failed else ""), flush=True)
    return exit_codes.CHECK_FAILED if checker.failed else exit_codes.OK

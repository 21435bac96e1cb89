"""Command-line entry point: parses arguments and dispatches; it holds no science.

Each command lives in its own module under :mod:`workbench.commands` and exposes

* ``HELP``: one line for ``workbench --help``;
* ``add_arguments(parser)``: adds its arguments to an ``argparse`` sub-parser;
* ``run(args) -> int``: does the work and returns the exit code.

Modules are discovered, so ``workbench --help`` lists exactly the commands that exist.

The options every command shares (``-q/--quiet``, ``-v/--verbose``, ``--log-file``,
``--progress``, ``--workers``, ``--workspace``/``--subject``) are defined once in
:mod:`workbench.commands._options`; ``-q``, ``-v`` and ``--log-file`` are global and may stand
before or after the command name, and :func:`main` sets the messages up from them once, before
the command runs. How a command ends maps to one exit code of :mod:`workbench.exit_codes`
(:func:`main`).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import pkgutil
import shlex
import sys
from typing import Sequence

from submodels.errors import BusyError, InputError, WriteFailure
from workbench import __version__, commands, exit_codes
from workbench.commands import _options
from workbench.extras import missing_extra_message


def _command_modules():
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"workbench.commands.{info.name}")
        yield info.name.replace("_", "-"), module


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """Return the top-level parser with one sub-command per module in :mod:`workbench.commands`.

    Parameters
    ----------
    only : str, optional
        Add the arguments of this command alone (the others are listed with their help line
        but their ``add_arguments`` is not called), so that a command whose options come from
        a heavy module does not slow every other command down.
    """
    parser = argparse.ArgumentParser(
        prog="workbench", allow_abbrev=False,   # a command's own --log is not an abbreviation of --log-file
        description="DAMMRL workbench: identify sub-models, design sub-controller banks, "
        "train the dual-agent policy, deploy to the robot and report.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    _options.add_global_options(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module in _command_modules():
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        if only is None or only == name:
            module.add_arguments(p)
            _options.add_global_options(p, in_command=True)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``workbench`` command line; returns the process exit code (:mod:`workbench.exit_codes`).

    ==========================================  ==================================================
    how the command ended                       exit code
    ==========================================  ==================================================
    its own result (a check passed or not, a    what ``run`` returned: ``OK``, ``CHECK_FAILED``,
    robot session's outcome)                    ``PROTECTIVE_STOP``
    a wrong command line, a missing extra       ``USAGE`` (argparse's own code)
    :class:`~submodels.errors.InputError`       ``BAD_INPUT``
    :class:`~submodels.errors.BusyError`        ``BUSY`` (another writer holds the directory)
    :class:`~submodels.errors.WriteFailure`,    ``WRITE_FAILED``
    or a refused write (disk full, ...)
    SIGINT (Ctrl-C)                             ``INTERRUPTED``
    any other exception                         ``INTERNAL``: the traceback goes to the log file
                                                (``--log-file``, else a new one in the temporary
                                                directory), one line on stderr names it
    ==========================================  ==================================================
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    command = _command_name(argv)
    known = {name for name, _ in _command_modules()}
    args = None
    try:
        parser = build_parser(only=command if command in known else "")
        args = parser.parse_args(argv)
        if not hasattr(args, "_run"):
            parser.print_help()
            return exit_codes.USAGE
        if args.quiet and args.verbose:
            parser.error("give -q/--quiet or -v/--verbose, not both")
        _options.configure_output(_options.verbosity(args))
        _options.configure_log_file(args.log_file, args.log_format)
        _options.detail(args)(f"workbench {command}: started (pid {os.getpid()}): {shlex.join(argv)}")
        code = int(args._run(args) or exit_codes.OK)
        _options.detail(args)(f"workbench {command}: exit code {code}")
        return code
    except InputError as exc:
        return _fail(command, str(exc), exit_codes.BAD_INPUT)
    except BusyError as exc:
        return _fail(command, str(exc), exit_codes.BUSY)
    except ModuleNotFoundError as exc:
        hint = missing_extra_message(exc)
        if hint is None:
            return _internal(command, args)
        return _fail(command, hint, exit_codes.USAGE)
    except KeyboardInterrupt:
        return _fail(command, "interrupted", exit_codes.INTERRUPTED, prefix="")
    except OSError as exc:
        failure = WriteFailure.from_os_error(exc, getattr(exc, "filename", None) or "?")
        if failure is None:
            return _internal(command, args)
        return _fail(command, str(failure), exit_codes.WRITE_FAILED)
    except Exception:
        return _internal(command, args)


def _command_name(argv: Sequence[str]) -> str | None:
    """The command's name: the first word that is neither an option nor a global option's value."""
    skip = False
    for a in argv:
        if skip:
            skip = False
        elif a in _options.GLOBAL_OPTIONS_WITH_VALUE:
            skip = True
        elif not a.startswith("-"):
            return a
    return None


def _fail(command: str | None, message: str, code: int, *, prefix: str = "error: ") -> int:
    """One line on stderr (and in the log file): ``workbench COMMAND: error: MESSAGE``; returns ``code``."""
    _options.to_log_file(logging.ERROR, f"workbench {command}: {prefix}{message} (exit code {code})")
    print(f"workbench {command}: {prefix}{message}", file=sys.stderr)
    return code


def _internal(command: str | None, args) -> int:
    """An error of the workbench's own: its traceback into the log file, one line on stderr naming it."""
    import datetime as _dt
    import tempfile
    import traceback

    text = traceback.format_exc()
    path = _options.log_file_of(args)
    try:
        if path is not None:
            logging.getLogger(_options.LOGGER).debug(f"workbench {command}: internal error\n{text.rstrip()}")
        else:
            stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
            fd, path = tempfile.mkstemp(prefix=f"workbench-{command or 'cli'}-{stamp}-", suffix=".log")
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(f"workbench {command}: internal error\n{text}")
    except OSError:             # no log can be written: the traceback goes to stderr instead
        print(text, file=sys.stderr, end="")
        path = "stderr above"
    last = text.rstrip().splitlines()[-1] if text.strip() else "unknown error"
    print(f"workbench {command}: internal error: {last} (traceback in {path}; please report it)", file=sys.stderr)
    return exit_codes.INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

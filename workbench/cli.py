"""Command-line entry point: parses arguments and dispatches; it holds no science.

Each command lives in its own module under :mod:`workbench.commands` and exposes

* ``HELP``: one line for ``workbench --help``;
* ``add_arguments(parser)``: adds its arguments to an ``argparse`` sub-parser;
* ``run(args) -> int``: does the work and returns the exit code.

Modules are discovered, so ``workbench --help`` lists exactly the commands that exist.

The options every command shares (``-q/--quiet``, ``-v/--verbose``, ``--progress``,
``--workers``, ``--workspace``/``--subject``) are defined once in
:mod:`workbench.commands._options`; ``-q`` and ``-v`` are global and may stand before or after
the command name, and :func:`main` sets the messages up from them once, before the command runs.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from typing import Sequence

from submodels.errors import InputError
from workbench import __version__, commands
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
        prog="workbench",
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
    """Run the ``workbench`` command line; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    known = {name for name, _ in _command_modules()}
    try:
        parser = build_parser(only=command if command in known else "")
        args = parser.parse_args(argv)
        if not hasattr(args, "_run"):
            parser.print_help()
            return 2
        if args.quiet and args.verbose:
            parser.error("give -q/--quiet or -v/--verbose, not both")
        _options.configure_output(_options.verbosity(args))
        return int(args._run(args) or 0)
    except InputError as exc:
        print(f"workbench {command}: error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        hint = missing_extra_message(exc)
        if hint is None:
            raise
        print(f"workbench {command}: error: {hint}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"workbench {command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

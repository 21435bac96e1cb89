"""Options shared by the ``workbench`` commands: one name and one meaning per idea, defined once.

Every command builds its shared options from here instead of its own ``add_argument`` calls:

===============================  ===========================================================
option                           meaning (every command that has it)
===============================  ===========================================================
``-q/--quiet``, ``-v/--verbose``  global (before or after the command name): messages on
                                 stderr; ``-q`` leaves warnings and errors, ``-v`` adds
                                 details (:func:`configure_output`, called once by the CLI)
``--progress/--no-progress``     live progress bars of training; default: on when stderr is
                                 a terminal and ``-q`` is not given (:func:`progress_enabled`)
``--workers N``                  worker processes for independent jobs, at most one per job
                                 (no other cap; ``--processes`` is a deprecated alias on
                                 ``reproduce``)
``--workspace DIR``              the workspace root; its subject lives in ``DIR/subjects/ID``
``--subject ID``                 the subject's id: the workspace subject, the ``subject`` of
                                 models written, the bundled recording of ``demo``
``--limits FILE``                a limits file, TOML (``.toml``) or JSON (``.json``) by its
                                 suffix on every command (``deploy``: the patient's,
                                 ``robot-sim``: the robot's; :func:`submodels.io.read_mapping`)
``--key-file KEY``               the robot link's shared session key (``deploy``,
                                 ``robot-sim``, ``robot-check``)
===============================  ===========================================================

A command that makes a subject artefact writes it into the workspace as a new version with
``--workspace DIR --subject ID`` instead of to ``--out`` (the two are exclusive), creating the
subject's workspace on the first write; a command that reads one takes the subject's newest
artefact of the kind it needs when its input is not given.

Messages go through the ``workbench`` logger (:func:`say`): results on stdout, everything else
on stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import logging
import sys
import time
from pathlib import Path
from typing import Any, Callable

from submodels.errors import InputError

LOGGER = "workbench"


# ---------------------------------------------------------------------------------------------
# Messages: -q / -v
# ---------------------------------------------------------------------------------------------
class _StderrHandler(logging.Handler):
    """Writes to whatever ``sys.stderr`` is at the time (so redirections and test captures see it)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(self.format(record) + "\n")
            sys.stderr.flush()
        except Exception:  # pragma: no cover - a closed stream
            self.handleError(record)


class _Formatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        text = record.getMessage()
        return f"workbench: {record.levelname.lower()}: {text}" if record.levelno >= logging.WARNING else text


def add_global_options(parser: argparse.ArgumentParser, *, in_command: bool = False) -> None:
    """``-q/--quiet`` and ``-v/--verbose`` on the top-level parser and (``in_command``) on every command's.

    On a command's parser the defaults are suppressed, so an option given before the command
    name is not reset by the command's parser.
    """
    default_q = argparse.SUPPRESS if in_command else False
    default_v = argparse.SUPPRESS if in_command else 0
    group = parser.add_argument_group("output (global options, before or after the command name)")
    group.add_argument("-q", "--quiet", action="store_true", default=default_q,
                       help="no messages on stderr except warnings and errors (results still go to stdout)")
    group.add_argument("-v", "--verbose", action="count", default=default_v,
                       help="more detail on stderr (repeatable)")
    add_log_file_options(group, in_command=in_command)


def verbosity(args: argparse.Namespace | None) -> int:
    """-1 with ``--quiet``, else the number of ``-v`` (0 when the options are absent)."""
    if args is None:
        return 0
    if getattr(args, "quiet", False):
        return -1
    return int(getattr(args, "verbose", 0) or 0)


def configure_output(level: int = 0) -> logging.Logger:
    """The one place where the command line's messages are set up: the ``workbench`` logger on stderr.

    Parameters
    ----------
    level : int
        :func:`verbosity`: -1 warnings and errors only, 0 messages, >= 1 debug details too.
    """
    log = logging.getLogger(LOGGER)
    for h in [h for h in log.handlers if isinstance(h, _StderrHandler)]:
        log.removeHandler(h)
    handler = _StderrHandler()
    handler.setFormatter(_Formatter())
    log.addHandler(handler)
    log.setLevel(logging.WARNING if level < 0 else logging.INFO if level == 0 else logging.DEBUG)
    log.propagate = False
    return log


def _logger(args: argparse.Namespace | None = None) -> logging.Logger:
    log = logging.getLogger(LOGGER)
    if not any(isinstance(h, _StderrHandler) for h in log.handlers):  # a command run without the CLI
        configure_output(verbosity(args))
    return log


def say(args: argparse.Namespace | None = None, *, prefix: str = "") -> Callable[[str], None]:
    """A ``say(text)`` for status messages on stderr (silent with ``-q``); ``prefix`` starts each line."""
    log = _logger(args)
    return lambda text: log.info(prefix + str(text))


def detail(args: argparse.Namespace | None = None) -> Callable[[str], None]:
    """Like :func:`say`, for details shown with ``-v`` only."""
    log = _logger(args)
    return lambda text: log.debug(str(text))


def warn(text: str) -> None:
    """A warning on stderr (shown at every verbosity)."""
    _logger().warning(text)


# ---------------------------------------------------------------------------------------------
# --progress / --no-progress, --workers, deprecated aliases
# ---------------------------------------------------------------------------------------------
def add_progress(parser: argparse.ArgumentParser, what: str = "training progress bars") -> None:
    """``--progress/--no-progress`` (default: on when stderr is a terminal and ``-q`` is not given)."""
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                        help=f"{what} on stderr (default: on when stderr is a terminal, off with -q)")


def progress_enabled(args: argparse.Namespace) -> bool:
    """Whether to show progress: ``--progress``/``--no-progress`` if given, else the default above."""
    given = getattr(args, "progress", None)
    if given is not None:
        return bool(given)
    isatty = getattr(sys.stderr, "isatty", None)
    return bool(isatty and isatty()) and verbosity(args) >= 0


class DeprecatedAlias(argparse.Action):
    """A hidden old spelling of an option: stores like it and warns that ``replacement`` is the name."""

    def __init__(self, option_strings, dest, *, replacement: str, **kwargs: Any):
        self.replacement = replacement
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        warn(f"{option_string} is deprecated; use {self.replacement}")
        setattr(namespace, self.dest, values)


def add_deprecated_alias(parser: argparse.ArgumentParser, old: str, new: str, dest: str, **kwargs: Any) -> None:
    """Accept ``old`` as a hidden alias of ``new`` (same ``dest``); using it prints a deprecation warning."""
    parser.add_argument(old, dest=dest, action=DeprecatedAlias, replacement=new, help=argparse.SUPPRESS,
                        default=argparse.SUPPRESS, **kwargs)


def add_workers(parser: argparse.ArgumentParser, *, default: int = 2, what: str = "runs trained in parallel",
                aliases: tuple[str, ...] = ()) -> None:
    """``--workers N``: worker processes (``aliases``: hidden deprecated old names)."""
    parser.add_argument("--workers", type=int, default=default, metavar="N",
                        help=f"worker processes, {what} (default {default}; at most one per job)")
    for old in aliases:
        add_deprecated_alias(parser, old, "--workers", "workers", type=int, metavar="N")


def workers(args: argparse.Namespace, *, low: int = 1) -> int:
    """``--workers``, checked to be >= ``low``."""
    n = args.workers
    if n < low:
        raise InputError(f"must be >= {low}, got {n}", column="--workers")
    return n


# ---------------------------------------------------------------------------------------------
# The robot link: --limits, --key-file
# ---------------------------------------------------------------------------------------------
def add_limits(parser: argparse.ArgumentParser, *, what: str, schema: str, default: str) -> None:
    """``--limits FILE``: ``what`` (schema ``schema``), TOML or JSON by the file's suffix; ``default`` without it."""
    parser.add_argument("--limits", metavar="LIMITS.toml|.json",
                        help=f"{what} ({schema}; TOML or JSON, by the suffix); default: {default}")


def add_key_file(parser: argparse.ArgumentParser, *, without: str) -> None:
    """``--key-file KEY``: the shared session key of the robot link; ``without``: what happens with none."""
    parser.add_argument("--key-file", metavar="KEY", help="shared session key file (mode 600); default: the "
                        f"DAMMRL_ROBOT_KEY environment variable, else none ({without})")


# ---------------------------------------------------------------------------------------------
# --workspace DIR --subject ID
# ---------------------------------------------------------------------------------------------
def add_workspace(parser: argparse.ArgumentParser, *, subject_help: str | None = None,
                  workspace_help: str | None = None, workspace_default: str | None = None,
                  subject_default: str | None = None, subject_required: bool = False) -> None:
    """``--workspace DIR`` and ``--subject ID`` (the subject id), with the command's own help lines."""
    group = parser.add_argument_group("subject workspace (DIR/subjects/ID, see docs/workbench.md)")
    default_text = f" (default {workspace_default})" if workspace_default else ""
    group.add_argument("--workspace", metavar="DIR", default=workspace_default,
                       help=(workspace_help or "workspace root: read inputs from and write the result into the "
                             "subject's workspace (created on the first write)") + default_text)
    group.add_argument("--subject", metavar="ID", default=subject_default, required=subject_required,
                       help=subject_help or "the subject's id (the workspace subject, with --workspace)")


def workspace(args: argparse.Namespace, *, create: bool) -> Any:
    """The :class:`workbench.workspace.SubjectWorkspace` of ``--workspace``/``--subject``, or None.

    ``create``: make the subject's workspace when it does not exist yet (commands that write);
    otherwise a missing one is an error saying how to create it.
    """
    root = getattr(args, "workspace", None)
    if root is None:
        return None
    if not getattr(args, "subject", None):
        raise InputError("--workspace needs --subject ID (the subject's id)", column="--subject")
    from workbench.workspace import SubjectWorkspace

    existed = (Path(root) / "subjects" / args.subject / "manifest.json").is_file()
    ws = SubjectWorkspace(root, args.subject, create=create)
    (detail(args) if existed else say(args))(f"{'subject workspace' if existed else 'created subject workspace'} "
                                              f"{ws.dir}")
    return ws


def writes_to_workspace(args: argparse.Namespace, *, out: str = "out", flag: str = "--out") -> bool:
    """Whether a command writes its result into the subject workspace (True) or to ``args.<out>``.

    Exactly one of ``--workspace`` and ``flag`` must be given; with ``--workspace``, ``--subject``
    must be a valid id. Checked before any work, so bad options cost nothing; the workspace itself
    is created by :func:`workspace` when the result is ready.
    """
    given = getattr(args, out, None)
    if getattr(args, "workspace", None) is not None:
        if given is not None:
            raise InputError(f"give {flag} or --workspace, not both (in a workspace the result is the "
                             "subject's next version)", column=flag)
        if not getattr(args, "subject", None):
            raise InputError("--workspace needs --subject ID (the subject's id)", column="--subject")
        from workbench.workspace import check_subject_id

        check_subject_id(args.subject, column="--subject")
        return True
    if given is None:
        raise InputError(f"give {flag} PATH, or --workspace DIR --subject ID to write into a subject workspace",
                         column=flag)
    return False


def newest(ws: Any, kind: str, stem: str | None, suffix: str | None, *, flag: str, what: str) -> Path:
    """The subject's newest artefact of ``kind`` (a default input), or an error naming ``flag``."""
    path = ws.latest(kind, stem, suffix)
    if path is None:
        raise InputError(f"the subject's workspace has no {what} yet: give {flag}, or make one first "
                         f"(see docs/workbench.md)", path=ws.kind_dir(kind))
    return path


def input_path(args: argparse.Namespace, attr: str, kind: str, stem: str | None, suffix: str | None, *,
               flag: str, what: str, required: bool = True) -> str | None:
    """An input file: ``args.<attr>`` if given, else with ``--workspace`` the subject's newest artefact.

    Without either: an error naming ``flag`` when ``required``, else None (the command's default).
    """
    given = getattr(args, attr, None)
    if given is not None:
        return str(given)
    if getattr(args, "workspace", None) is not None:
        path = newest(workspace(args, create=False), kind, stem, suffix, flag=flag, what=what)
        say(args)(f"{what}: {path} (the subject's newest; {flag} picks another)")
        return str(path)
    if required:
        raise InputError(f"give {flag} (the {what}), or --workspace DIR --subject ID for the subject's newest",
                         column=flag)
    return None


# ---------------------------------------------------------------------------------------------
# --log-file PATH [--log-format text|json]
# ---------------------------------------------------------------------------------------------
#: Global options that take a value (the CLI skips their values when it looks for the command's name).
GLOBAL_OPTIONS_WITH_VALUE = ("--log-file", "--log-format")
#: Loggers of the lower layers whose records reach the command's stderr and log file too.
LIBRARY_LOGGERS = ("rl", "identification", "submodels")


def add_log_file_options(group: Any, *, in_command: bool = False) -> None:
    """``--log-file PATH`` and ``--log-format {text,json}`` (global, like ``-q``/``-v``)."""
    default = argparse.SUPPRESS if in_command else None
    group.add_argument("--log-file", metavar="PATH", default=default,
                       help="also write every message (details and an internal error's traceback included) "
                            "to PATH, appended; JSON lines when PATH ends with .jsonl or with --log-format json")
    group.add_argument("--log-format", choices=("text", "json"), default=default,
                       help="format of --log-file (default: json for a .jsonl path, else text)")


class _JsonLinesFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        import json

        row = {"time_utc": self.formatTime(record), "level": record.levelname.lower(), "logger": record.name,
               "pid": record.process, "message": record.getMessage()}
        if record.exc_info:
            row["traceback"] = self.formatException(record.exc_info)
        return json.dumps(row, ensure_ascii=False)


class _TextFormatter(logging.Formatter):
    def __init__(self) -> None:
        super().__init__("%(asctime)s %(levelname)s %(name)s[%(process)d]: %(message)s")


for _formatter in (_JsonLinesFormatter, _TextFormatter):
    _formatter.converter = time.gmtime
    _formatter.default_time_format = "%Y-%m-%dT%H:%M:%S"
    _formatter.default_msec_format = "%s.%03dZ"


class _LogFileHandler(logging.FileHandler):
    """The ``--log-file`` handler (told apart from the stderr handler when the CLI sets up again)."""


class _Forward(logging.Handler):
    """Hands a lower layer's record to the ``workbench`` logger's handlers (stderr, log file)."""

    def emit(self, record: logging.LogRecord) -> None:
        logging.getLogger(LOGGER).handle(record)


def configure_log_file(path: str | Path | None, log_format: str | None = None) -> logging.Handler | None:
    """Route messages to the ``--log-file``: every level, plain text or JSON lines; returns its handler.

    Also routes the lower layers' loggers (:data:`LIBRARY_LOGGERS`) to the ``workbench`` logger's
    handlers, so their notes reach stderr (at the ``-q``/``-v`` level) and the log file.
    Called by the CLI after :func:`configure_output`; ``path`` None: no log file.
    """
    log = logging.getLogger(LOGGER)
    for h in [h for h in log.handlers if isinstance(h, _LogFileHandler)]:
        log.removeHandler(h)
        h.close()
    stderr_level = log.level or logging.INFO
    for h in log.handlers:
        if isinstance(h, _StderrHandler):
            h.setLevel(stderr_level)
    handler = None
    if path is not None:
        fmt = log_format or ("json" if str(path).endswith(".jsonl") else "text")
        try:
            handler = _LogFileHandler(path, mode="a", encoding="utf-8")
        except OSError as exc:
            from submodels.errors import WriteFailure

            failure = WriteFailure.from_os_error(exc, path, detail="opening the log file")
            if failure is None:
                raise InputError(f"cannot open the log file: {exc.strerror or exc}", path=path) from None
            raise failure from None
        handler.setFormatter(_JsonLinesFormatter() if fmt == "json" else _TextFormatter())
        handler.setLevel(logging.DEBUG)
        log.addHandler(handler)
        log.setLevel(logging.DEBUG)          # the stderr handler keeps its own level
    for name in LIBRARY_LOGGERS:
        lib = logging.getLogger(name)
        if not any(isinstance(h, _Forward) for h in lib.handlers):
            lib.addHandler(_Forward())
        lib.setLevel(min(log.level, stderr_level))
        lib.propagate = False
    return handler


def to_log_file(level: int, text: str) -> None:
    """A record for the ``--log-file`` alone (the CLI's own error lines, which it prints itself)."""
    log = logging.getLogger(LOGGER)
    record = log.makeRecord(LOGGER, level, __file__, 0, text, None, None)
    for h in log.handlers:
        if isinstance(h, _LogFileHandler):
            h.handle(record)


def log_file_of(args: argparse.Namespace | None) -> str | None:
    """The ``--log-file`` given, or None."""
    return getattr(args, "log_file", None) if args is not None else None


# ---------------------------------------------------------------------------------------------
# One writer per directory: the lock a writing command holds
# ---------------------------------------------------------------------------------------------
def writer_lock(args: argparse.Namespace, directory: str | Path | None = None, *,
                what: str = "output directory") -> contextlib.AbstractContextManager[Any]:
    """The lock a writing command holds from start to end (:func:`submodels.locking.lock_directory`).

    With ``--workspace DIR --subject ID``: the subject workspace's lock
    (:func:`workbench.workspace.writer_lock`); otherwise ``directory`` (an output or run
    directory), or nothing when the command writes single files (they are atomic).
    """
    if getattr(args, "workspace", None) is not None and getattr(args, "subject", None):
        from workbench.workspace import check_subject_id, writer_lock as workspace_lock

        check_subject_id(args.subject, column="--subject")
        return workspace_lock(args.workspace, args.subject)
    if directory is not None:
        from submodels.locking import lock_directory

        return lock_directory(directory, what=what)
    return contextlib.nullcontext()


def run_dir_written(args: argparse.Namespace) -> str | None:
    """The directory ``evaluate``/``export`` write outside a workspace: ``--out``, else an existing ``RUN``."""
    if getattr(args, "out", None):
        return args.out
    run_dir = getattr(args, "run_dir", None)
    return run_dir if run_dir and Path(run_dir).is_dir() else None


def locks_output(directory: Callable[[argparse.Namespace], str | Path | None] | None = None, *,
                 what: str = "output directory", when: Callable[[argparse.Namespace], bool] | None = None
                 ) -> Callable[[Callable[[argparse.Namespace], int]], Callable[[argparse.Namespace], int]]:
    """Decorate a command's ``run(args)`` to hold :func:`writer_lock` while it runs.

    ``directory(args)``: the directory it writes outside a workspace (None: none to lock);
    ``when(args)``: whether this invocation writes at all (default: it does).
    A second writer of the same directory stops at once (:class:`submodels.errors.BusyError`,
    exit code :data:`workbench.exit_codes.BUSY`).
    """
    def decorate(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
        @functools.wraps(run)
        def locked(args: argparse.Namespace) -> int:
            if when is not None and not when(args):
                return run(args)
            with writer_lock(args, None if directory is None else directory(args), what=what):
                return run(args)
        return locked
    return decorate


__all__ = ["add_global_options", "verbosity", "configure_output", "say", "detail", "warn", "add_progress",
           "progress_enabled", "DeprecatedAlias", "add_deprecated_alias", "add_workers", "workers", "add_limits",
           "add_key_file", "add_workspace", "workspace", "writes_to_workspace", "newest", "input_path", "writer_lock",
           "locks_output", "run_dir_written", "add_log_file_options", "configure_log_file", "log_file_of",
           "to_log_file", "LIBRARY_LOGGERS", "GLOBAL_OPTIONS_WITH_VALUE"]

"""The workbench's process exit codes: one table, used by every command.

:data:`TABLE` holds each code, its name and its meaning; the constants below are its names, the
table in this docstring and the README's section "Exit codes" are made from it
(:func:`markdown_table`; ``tests/test_exit_codes.py`` checks the README against it).
"""

from __future__ import annotations

OK = 0
CHECK_FAILED = 1
USAGE = 2
PROTECTIVE_STOP = 3
BAD_INPUT = 4
BUSY = 5
WRITE_FAILED = 6
INTERNAL = 70
INTERRUPTED = 130

#: (code, name, meaning), in the order of the codes.
TABLE: tuple[tuple[int, str, str], ...] = (
    (OK, "OK", "the command did what it was asked and every check passed"),
    (CHECK_FAILED, "CHECK_FAILED", "the command ran, but a check it reports failed (a design spec, a session spec, "
                                   "a redesign that does not pass)"),
    (USAGE, "USAGE", "the command line is wrong (argparse's own code), or the command needs an extra that is "
                     "not installed"),
    (PROTECTIVE_STOP, "PROTECTIVE_STOP", "a robot session ended in a protective stop"),
    (BAD_INPUT, "BAD_INPUT", "a file, column or field given by the user cannot be used (the message names it)"),
    (BUSY, "BUSY", "the output directory or subject workspace is being written by another command (the message "
                   "names its PID, command and start time)"),
    (WRITE_FAILED, "WRITE_FAILED", "a file could not be written (disk full, quota, file size limit, read-only, "
                                   "permission, failed fsync); nothing half-written is left, run it again once "
                                   "there is space"),
    (INTERNAL, "INTERNAL", "an error of the workbench's own; its traceback is in the log file (``--log-file``, "
                           "else a new file in the temporary directory, named on stderr)"),
    (INTERRUPTED, "INTERRUPTED", "stopped by the user (SIGINT, Ctrl-C) outside a robot session"),
)


def markdown_table() -> str:
    """The README's table of exit codes (Markdown), made from :data:`TABLE`."""
    rows = ["| code | name | meaning |", "|---|---|---|"]
    rows += [f"| {code} | `{name}` | {meaning.replace('``', '`')} |" for code, name, meaning in TABLE]
    return "\n".join(rows) + "\n"


def _rst_table() -> str:
    lines = [f"* ``{code}`` ``{name}``: {meaning}" for code, name, meaning in TABLE]
    return "\n".join(lines) + "\n"


__doc__ = (__doc__ or "") + "\n" + _rst_table()

__all__ = ["OK", "CHECK_FAILED", "USAGE", "PROTECTIVE_STOP", "BAD_INPUT", "BUSY", "WRITE_FAILED",
           "INTERNAL", "INTERRUPTED", "TABLE", "markdown_table"]

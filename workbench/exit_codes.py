"""The workbench's process exit codes: one table, used by every command.

=====  ==================  ================================================================
code   name                meaning
=====  ==================  ================================================================
0      ``OK``              the command did what it was asked and every check passed
1      ``CHECK_FAILED``    the command ran, but a check it reports failed (a design spec, a
                           session spec, a conformance check, a redesign that did not pass)
2      ``USAGE``           the command line is wrong (argparse's own code)
3      ``PROTECTIVE_STOP`` a robot session ended in a protective stop
4      ``BAD_INPUT``       a file, column or field given by the user cannot be used
5      ``BUSY``            the output directory or workspace is held by another writer
6      ``WRITE_FAILED``    a file could not be written (disk full, quota, read-only, permission,
                           failed fsync); nothing half-written is left
70     ``INTERNAL``        an error of the workbench's own; its traceback is in the log
130    ``INTERRUPTED``     stopped by the user (SIGINT) outside a robot session
=====  ==================  ================================================================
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

__all__ = ["OK", "CHECK_FAILED", "USAGE", "PROTECTIVE_STOP", "BAD_INPUT", "BUSY", "WRITE_FAILED",
           "INTERNAL", "INTERRUPTED"]

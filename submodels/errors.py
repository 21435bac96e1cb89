"""Error types shared by every package of the workbench.

Every error caused by user input names where the problem is (file, line, column or
field) so that a researcher can fix the recording or configuration without reading code.
"""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """Bad user input: a file, column, line or configuration field that cannot be used.

    Parameters
    ----------
    message : str
        What is wrong, in words a user understands.
    path : str or Path, optional
        The file the problem is in.
    line : int, optional
        1-based line number in ``path`` (the header is line 1).
    column : str, optional
        Column or field name.
    """

    def __init__(self, message: str, *, path: str | Path | None = None,
                 line: int | None = None, column: str | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        self.column = column
        self.reason = message
        where = []
        if self.path is not None:
            where.append(self.path)
        if line is not None:
            where.append(f"line {line}")
        if column is not None:
            where.append(f"column '{column}'")
        prefix = ", ".join(where)
        super().__init__(f"{prefix}: {message}" if prefix else message)


class ConfigError(InputError):
    """An invalid configuration value (dataclass field, settings file entry)."""

"""Package exports imported on first use (PEP 562), for the notebook API of each package.

``from rl import train`` or ``from workbench import run_pipeline`` should work without making
every ``import rl`` pay for torch, or every ``workbench`` command for the whole pipeline. A
package calls :func:`lazy_exports` at the end of its ``__init__`` with ``{name: module}``; the
name is imported from its module on first access and then kept in the package.

A package's exported name must not also be the name of one of its submodules: the import system binds
every submodule it loads onto its package, which would replace the export (``tests/test_architecture.py``
checks it).
"""

from __future__ import annotations

import importlib
import sys
from typing import Any, Mapping

_EXPORTS = "__lazy_exports__"


def lazy_exports(package: str, sources: Mapping[str, str]) -> None:
    """Export each ``name`` of ``sources`` from ``package``, imported from ``sources[name]`` on first use.

    Parameters
    ----------
    package : str
        The package's ``__name__`` (the call sits in its ``__init__``).
    sources : mapping of str to str
        Exported name -> the module that defines it (e.g. ``{"train": "rl.training"}``).

    Raises
    ------
    AttributeError
        On access of a name that is neither exported nor in the package.
    """
    module = sys.modules[package]
    exports = dict(sources)
    module.__dict__[_EXPORTS] = exports

    def __getattr__(name: str) -> Any:
        try:
            source = exports[name]
        except KeyError:
            raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
        value = getattr(importlib.import_module(source), name)
        module.__dict__[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted({*module.__dict__, *exports})

    module.__dict__["__getattr__"] = __getattr__
    module.__dict__["__dir__"] = __dir__


__all__ = ["lazy_exports"]

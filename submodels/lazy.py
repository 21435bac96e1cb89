"""Package exports imported on first use (PEP 562), for the notebook API of each package.

``from rl import train`` or ``from workbench import run_pipeline`` should work without making
every ``import rl`` pay for torch, or every ``workbench`` command for the whole pipeline. A
package calls :func:`lazy_exports` at the end of its ``__init__`` with ``{name: module}``; the
name is imported from its module on first access and then kept in the package.

Names that are also submodules
------------------------------
``workbench.redesign`` is both the module ``workbench/redesign.py`` and the function
:func:`workbench.redesign.redesign`. The import system binds every submodule it loads onto its package
(``workbench.redesign = <module>``), which would make ``from workbench import redesign`` give the module or
the function depending on what was imported before. For an exported name the package keeps the function: that
binding is ignored, and the module stays reachable as ``importlib.import_module("workbench.redesign")`` (or
``sys.modules["workbench.redesign"]``, or ``from workbench.redesign import ...``, which work as always).
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import Any, Mapping

_EXPORTS = "__lazy_exports__"


class _Package(types.ModuleType):
    """A package whose exported names are not replaced by the submodules of the same name."""

    def __setattr__(self, name: str, value: Any) -> None:
        exports = self.__dict__.get(_EXPORTS, {})
        if (name in exports and isinstance(value, types.ModuleType)
                and value.__name__ == f"{self.__name__}.{name}"):
            return      # the import system binding the submodule ``package.name``: the export wins
        super().__setattr__(name, value)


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
    module.__class__ = _Package
    for name in exports:        # a submodule of an exported name, bound before this call
        bound = module.__dict__.get(name)
        if isinstance(bound, types.ModuleType) and bound.__name__ == f"{package}.{name}":
            del module.__dict__[name]


__all__ = ["lazy_exports"]

"""Optional dependencies: which extra of ``dammrl-workbench`` brings a missing module.

The core install identifies, designs, filters, deploys and reports; training needs torch. The
command line turns a :class:`ModuleNotFoundError` of an optional module into one message naming
the extra to install (:func:`missing_extra_message`), in one place for every command.
"""

from __future__ import annotations

#: Top-level module -> the extra of ``dammrl-workbench`` that installs it.
EXTRA_OF_MODULE: dict[str, str] = {
    "torch": "train",
    "pettingzoo": "train",
    "gymnasium": "train",
    "onnx": "onnx",
    "onnxscript": "onnx",
    "onnxruntime": "onnx",
    "ray": "ray",
    "pylsl": "lsl",
    "pyxdf": "lsl",
    "tensorboard": "tensorboard",
    "stable_baselines3": "test",
    "selenium": "test",
}


def missing_extra_message(exc: ModuleNotFoundError) -> str | None:
    """The install hint for ``exc`` when it names an optional module, else ``None``.

    Parameters
    ----------
    exc : ModuleNotFoundError
        The error of a failed import (its ``name`` is the module, e.g. ``"torch.nn"``).

    Returns
    -------
    str or None
        e.g. ``"this needs torch, which the core install leaves out: pip install
        'dammrl-workbench[train]'"``.
    """
    top = (exc.name or "").split(".")[0]
    extra = EXTRA_OF_MODULE.get(top)
    if extra is None:
        return None
    return f"this needs {top}, which the core install leaves out: pip install 'dammrl-workbench[{extra}]'"


__all__ = ["EXTRA_OF_MODULE", "missing_extra_message"]

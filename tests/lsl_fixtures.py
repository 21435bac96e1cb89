"""Lab Streaming Layer on loopback only, for every test and benchmark that touches LSL.

LSL finds streams by UDP multicast and broadcast on the local network by default. The shipped
``tests/lsl_api.cfg`` keeps it on this machine (IPv6 off, resolve scope ``machine`` with
127.0.0.1 only, every wider multicast list empty, 127.0.0.1 as the one known peer). liblsl reads
the file named by ``LSLAPICFG`` once, when first used, so :func:`use_loopback_lsl` must run before
``pylsl`` is imported: ``tests/conftest.py`` calls it when pytest loads it (before any test module),
its session fixture checks it for every test, and child processes inherit the variable.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

LSL_API_CFG = Path(__file__).resolve().with_name("lsl_api.cfg")


def use_loopback_lsl() -> Path:
    """Point ``LSLAPICFG`` at the loopback-only configuration; returns its path.

    Raises
    ------
    RuntimeError
        pylsl was imported before with another configuration (liblsl would keep that one).
    """
    if "pylsl" in sys.modules and sys.modules["pylsl"] is not None and os.environ.get("LSLAPICFG") != str(LSL_API_CFG):
        raise RuntimeError("pylsl was imported before LSLAPICFG pointed at the loopback-only configuration")
    os.environ["LSLAPICFG"] = str(LSL_API_CFG)
    return LSL_API_CFG

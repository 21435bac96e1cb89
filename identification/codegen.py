"""Compiled CasADi functions: C code generation, a system C compiler and an on-disk cache.

CasADi evaluates a :class:`casadi.Function` in its virtual machine by default. The same function
can be written out as C (:class:`casadi.CodeGenerator`), compiled to a shared library and loaded
back with :func:`casadi.external`; the compiled function gives the same numbers (the tests check
bit-for-bit agreement at the default flags) and evaluates the fits' sensitivity scans about 3x
faster (``benchmarks/bench_identify.py`` reports both modes).

Where it applies: :func:`identification.lsq.chunked_scan` compiles the per-chunk scan of each
model structure once (about 0.2 s with gcc); the library is cached on disk, keyed by a hash of
the generated source, the compiler and its flags, so later processes only load it.

Settings (environment variables):

``DAMMRL_CASADI_CODEGEN``
    ``auto`` (default): compile when a C compiler is found, else use the virtual machine (one
    warning). ``on``: compile or fail with :class:`CodegenError`. ``off``: never compile.
``DAMMRL_CACHE_DIR``
    Cache root (default ``$XDG_CACHE_HOME/dammrl`` or ``~/.cache/dammrl``); libraries go to
    ``<root>/casadi-<version>/``.
``CC``
    The C compiler (default the first of ``cc``, ``gcc``, ``clang`` on ``PATH``).

A library is written to a temporary file and renamed into place, so concurrent processes (the
sweep's workers) never load a half-written file; one that fails to load is rebuilt.
"""

from __future__ import annotations

import hashlib
import os
import shlex
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi as ca

#: Compiler flags. ``-O2`` without ``-ffast-math`` keeps IEEE semantics, so results equal the VM's.
CFLAGS = ("-O2", "-fPIC", "-shared")
#: Longest a single compilation may take [s].
COMPILE_TIMEOUT_S = 300.0
_MODES = ("auto", "on", "off")
_mode_override: str | None = None
_warned = False


class CodegenError(RuntimeError):
    """Compilation was required (``DAMMRL_CASADI_CODEGEN=on``) but is not possible."""


def mode() -> str:
    """The active mode: :func:`set_mode`'s, else ``$DAMMRL_CASADI_CODEGEN``, else ``auto``."""
    if _mode_override is not None:
        return _mode_override
    value = os.environ.get("DAMMRL_CASADI_CODEGEN", "auto").strip().lower() or "auto"
    if value not in _MODES:
        raise CodegenError(f"DAMMRL_CASADI_CODEGEN={value!r}: expected one of {', '.join(_MODES)}")
    return value


def set_mode(value: str | None) -> None:
    """Override the mode for this process (``None``: back to the environment variable).

    Solvers already built keep the functions they were built with; call
    :func:`identification.lsq.clear_cache` after changing the mode.
    """
    global _mode_override
    if value is not None and value not in _MODES:
        raise CodegenError(f"codegen mode {value!r}: expected one of {', '.join(_MODES)}")
    _mode_override = value


def compiler() -> list[str] | None:
    """The C compiler command (``$CC`` split like a shell would, or one found on ``PATH``), or None."""
    cc = os.environ.get("CC")
    if cc:
        argv = shlex.split(cc)
        return argv if argv and shutil.which(argv[0]) else None
    for name in ("cc", "gcc", "clang"):
        path = shutil.which(name)
        if path:
            return [path]
    return None


def cache_dir() -> Path:
    """Directory of the compiled libraries for this CasADi version."""
    root = os.environ.get("DAMMRL_CACHE_DIR")
    if not root:
        xdg = os.environ.get("XDG_CACHE_HOME")
        root = os.path.join(xdg, "dammrl") if xdg else os.path.join(os.path.expanduser("~"), ".cache", "dammrl")
    return Path(root) / f"casadi-{ca.__version__}"


def _unavailable(why: str) -> None:
    """Mode ``on``: raise; mode ``auto``: warn once that the virtual machine is used."""
    global _warned
    if mode() == "on":
        raise CodegenError(why)
    if not _warned:
        _warned = True
        warnings.warn(f"CasADi functions run interpreted (slower): {why}. Set DAMMRL_CASADI_CODEGEN=off "
                      "to silence this.", RuntimeWarning, stacklevel=3)


def compiled(fn: ca.Function) -> ca.Function:
    """``fn`` compiled to native code (cached on disk), or ``fn`` itself where that is off or impossible.

    Parameters
    ----------
    fn : casadi.Function
        Any CasADi function (SX or MX) that supports code generation.

    Returns
    -------
    casadi.Function
        An external function with the same inputs and outputs, or ``fn``.

    Raises
    ------
    CodegenError
        In mode ``on`` when no compiler is found or compilation fails.
    """
    if mode() == "off":
        return fn
    cc = compiler()
    if cc is None:
        _unavailable("no C compiler found (set CC, or install gcc or clang)")
        return fn
    name = fn.name()
    with tempfile.TemporaryDirectory(prefix="dammrl-cg-") as tmp:
        try:
            gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
            gen.add(fn)
            gen.generate(tmp + os.sep)
        except RuntimeError as exc:  # a function CasADi cannot write out as C
            _unavailable(f"CasADi cannot generate C for {name}: {str(exc).strip()[-300:]}")
            return fn
        source = Path(tmp, f"{name}.c")
        key = hashlib.sha256(source.read_bytes() + "\0".join(cc + list(CFLAGS)).encode()).hexdigest()[:24]
        target_dir = cache_dir()
        target = target_dir / f"{name}-{key}.so"
        if target.exists():
            try:
                return ca.external(name, str(target))
            except RuntimeError:
                target.unlink(missing_ok=True)  # unreadable (e.g. truncated by a full disk): rebuild it
        try:
            target_dir.mkdir(parents=True, exist_ok=True)
            fd, partial = tempfile.mkstemp(prefix=f".{name}-", suffix=".so", dir=target_dir)
            os.close(fd)
        except OSError as exc:
            _unavailable(f"cache directory {target_dir} is not writable ({exc}); set DAMMRL_CACHE_DIR")
            return fn
        try:
            proc = subprocess.run([*cc, *CFLAGS, str(source), "-o", partial, "-lm"], capture_output=True,
                                  text=True, timeout=COMPILE_TIMEOUT_S)
            if proc.returncode != 0:
                _unavailable(f"{' '.join(cc)} failed on {name}.c (exit {proc.returncode}): "
                             f"{proc.stderr.strip()[-500:]}")
                return fn
            os.replace(partial, target)
        except (OSError, subprocess.TimeoutExpired) as exc:
            _unavailable(f"{' '.join(cc)} could not compile {name}.c: {exc}")
            return fn
        finally:
            if os.path.exists(partial):
                os.unlink(partial)
    return ca.external(name, str(target))

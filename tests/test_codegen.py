"""identification.codegen: compiled CasADi functions equal the interpreted ones; cache and fallbacks."""

from __future__ import annotations

import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from identification import codegen, lsq
from identification.biofeedback_fit import BiofeedbackEstimator
from identification.subject_fit import identify
from identification.plant_fit import PlantEstimator
from identification.recording import find_segments, load_recordings
from identification.synthetic import recordings_of

DATA = Path(__file__).resolve().parents[1] / "data"
needs_cc = pytest.mark.skipif(codegen.compiler() is None, reason="no C compiler on this machine")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """A fresh cache directory, mode from the environment, the one-time warning re-armed."""
    monkeypatch.setenv("DAMMRL_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("DAMMRL_CASADI_CODEGEN", raising=False)
    monkeypatch.setattr(codegen, "_warned", False)
    codegen.set_mode(None)
    yield tmp_path
    codegen.set_mode(None)


def _toy() -> ca.Function:
    """A small nonlinear SX function with a matrix output (known values at a chosen point)."""
    x = ca.SX.sym("x", 3)
    m = ca.vertcat(ca.horzcat(ca.sin(x[0]), x[1] * x[2]), ca.horzcat(ca.exp(-x[2]), x[0] ** 3))
    return ca.Function("toy_fn", [x], [m, ca.sumsqr(x)])


@needs_cc
def test_compiled_function_equals_the_interpreted_one(cache):
    f = _toy()
    g = codegen.compiled(f)
    assert g is not f and g.is_a("External")
    x = np.array([0.3, -1.7, 2.5])
    m, s = g(x)
    np.testing.assert_array_equal(np.asarray(m), np.asarray(f(x)[0]))
    np.testing.assert_allclose(np.asarray(m), [[np.sin(0.3), -1.7 * 2.5], [np.exp(-2.5), 0.3 ** 3]], rtol=1e-15)
    assert float(s) == pytest.approx(0.09 + 2.89 + 6.25, rel=1e-15)
    assert len(list(codegen.cache_dir().glob("toy_fn-*.so"))) == 1


@needs_cc
def test_second_use_loads_the_cached_library_without_compiling(cache, monkeypatch):
    codegen.compiled(_toy())

    def no_compiler(*args, **kwargs):
        raise AssertionError("compiled again although the library is cached")

    monkeypatch.setattr(subprocess, "run", no_compiler)
    g = codegen.compiled(_toy())
    assert g.is_a("External")
    assert float(g(np.ones(3))[1]) == 3.0


@needs_cc
def test_a_corrupt_cached_library_is_rebuilt(cache):
    codegen.compiled(_toy())
    (lib,) = codegen.cache_dir().glob("toy_fn-*.so")
    lib.write_bytes(b"not a shared library")
    g = codegen.compiled(_toy())
    assert float(g(np.ones(3))[1]) == 3.0
    assert lib.stat().st_size > 1000
    assert not list(codegen.cache_dir().glob(".toy_fn-*"))  # no temporary file left behind


def test_mode_off_returns_the_function_itself(cache, monkeypatch):
    monkeypatch.setenv("DAMMRL_CASADI_CODEGEN", "off")
    f = _toy()
    assert codegen.compiled(f) is f
    assert not codegen.cache_dir().exists()


def test_missing_compiler_falls_back_with_one_warning_or_fails_in_mode_on(cache, monkeypatch):
    monkeypatch.setenv("CC", "/nonexistent/cc")
    f = _toy()
    with pytest.warns(RuntimeWarning, match="no C compiler found"):
        assert codegen.compiled(f) is f
    monkeypatch.setenv("DAMMRL_CASADI_CODEGEN", "on")
    with pytest.raises(codegen.CodegenError, match="no C compiler found"):
        codegen.compiled(f)


def test_failing_compiler_falls_back_or_fails_in_mode_on(cache, monkeypatch):
    monkeypatch.setenv("CC", "false")  # exits 1 without output
    f = _toy()
    with pytest.warns(RuntimeWarning, match=r"false failed on toy_fn\.c \(exit 1\)"):
        assert codegen.compiled(f) is f
    assert not list(codegen.cache_dir().glob("*toy_fn*"))  # nothing half-written
    codegen.set_mode("on")
    with pytest.raises(codegen.CodegenError, match=r"failed on toy_fn\.c"):
        codegen.compiled(f)


def test_bad_mode_names_the_variable(cache, monkeypatch):
    monkeypatch.setenv("DAMMRL_CASADI_CODEGEN", "fast")
    with pytest.raises(codegen.CodegenError, match="DAMMRL_CASADI_CODEGEN='fast'"):
        codegen.mode()
    with pytest.raises(codegen.CodegenError, match="expected one of auto, on, off"):
        codegen.set_mode("yes")


def _fit_both_ways(fit):
    """``fit()`` with compiled scans and with the virtual machine (fresh solvers each time)."""
    out = {}
    for m in ("on", "off"):
        codegen.set_mode(m)
        lsq.clear_cache()
        out[m] = fit()
    lsq.clear_cache()
    return out["on"], out["off"]


@needs_cc
def test_identification_is_identical_compiled_and_interpreted(cache):
    """Same subject, both evaluation modes: the same iterations and the same parameters."""
    on, off = _fit_both_ways(lambda: identify(recordings_of(DATA, "subject05")))
    assert on.biofeedback.solver["evaluation"] == "compiled C"
    assert off.biofeedback.solver["evaluation"] == "CasADi virtual machine"
    for a, b in zip(on.candidates + [on.plant], off.candidates + [off.plant]):
        assert a.solver["iterations"] == b.solver["iterations"]
        for name, value in a.params.items():
            assert value == pytest.approx(b.params[name], rel=1e-12, abs=1e-15), name
        assert a.fit_percent == pytest.approx(b.fit_percent, abs=1e-9)


@needs_cc
def test_each_estimator_records_how_it_evaluated(cache):
    segs = [s for r in load_recordings(recordings_of(DATA, "subject01")) for s in find_segments(r)]
    bio = [s for s in segs if s.kind == "biofeedback"]
    plant = [s for s in segs if s.kind == "plant"]
    codegen.set_mode("on")
    lsq.clear_cache()
    assert BiofeedbackEstimator("fopdt").fit(bio).fit_.solver["evaluation"] == "compiled C"
    assert PlantEstimator().fit(plant).fit_.solver["evaluation"] == "compiled C"
    lsq.clear_cache()


def test_a_function_without_c_code_falls_back(cache):
    """A Python callback has no C form (CasADi writes an ``#error``): auto mode keeps it interpreted."""

    class Twice(ca.Callback):
        def __init__(self):
            ca.Callback.__init__(self)
            self.construct("twice_cb", {})

        def eval(self, arg):
            return [2 * arg[0]]

    cb = Twice()
    x = ca.MX.sym("x")
    f = ca.Function("uses_callback", [x], [cb(x)])
    with pytest.warns(RuntimeWarning, match=r"failed on uses_callback\.c(.|\n)*not supported for CallbackInternal"):
        assert codegen.compiled(f) is f
    assert float(f(3.0)) == 6.0
    codegen.set_mode("on")
    with pytest.raises(codegen.CodegenError, match="uses_callback"):
        codegen.compiled(f)


@needs_cc
def test_unwritable_cache_falls_back_to_the_virtual_machine(cache, monkeypatch):
    blocker = cache / "a-file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("DAMMRL_CACHE_DIR", str(blocker / "cache"))
    f = _toy()
    with pytest.warns(RuntimeWarning, match=r"cache directory .*a-file/cache/casadi-.* is not writable"):
        assert codegen.compiled(f) is f

"""Session-wide test settings."""

from __future__ import annotations

import os

import pytest

import background_check  # tests dir on sys.path
from lsl_fixtures import LSL_API_CFG, use_loopback_lsl

use_loopback_lsl()      # Lab Streaming Layer on loopback only, before any test module can import pylsl


@pytest.hookimpl(trylast=True)          # after the -m / -k deselection
def pytest_collection_modifyitems(config, items):
    """The packaging check starts now, in the background (``tests/background_check.py``); its test runs last."""
    if not config.option.collectonly:
        background_check.start(items)


def pytest_sessionfinish(session, exitstatus):
    background_check.stop()


@pytest.fixture(autouse=True, scope="session")
def _loopback_lsl():
    """Every test (and the processes it starts) sees LSLAPICFG = tests/lsl_api.cfg (loopback only)."""
    use_loopback_lsl()
    yield LSL_API_CFG


@pytest.fixture(autouse=True, scope="session")
def _compiled_function_cache(tmp_path_factory):
    """Compile CasADi functions into a per-session cache (not the user's ``~/.cache``).

    Subprocesses (the CLI tests) inherit the variable, so they load what the session compiled.
    """
    old = os.environ.get("DAMMRL_CACHE_DIR")
    os.environ["DAMMRL_CACHE_DIR"] = str(tmp_path_factory.mktemp("dammrl-cache"))
    yield
    if old is None:
        os.environ.pop("DAMMRL_CACHE_DIR", None)
    else:
        os.environ["DAMMRL_CACHE_DIR"] = old


@pytest.fixture(params=("python", "cpp"))
def robot_end(request):
    """``robot-sim`` arguments for each robot end (the Python reference and the C++ robot end, robot-end/)."""
    from robot_helpers import robot_end_args

    return robot_end_args(request.param)


@pytest.fixture(params=("python", "cpp"))
def robot_server_cls(request):
    """The robot server of each end: ``RobotSimServer`` (Python) or ``CppRobotServer`` (the C++ end, a child process)."""
    from robot_helpers import robot_end_args, robot_server

    robot_end_args(request.param)
    return robot_server(request.param)


@pytest.fixture(scope="module")
def coach_run_dir(tmp_path_factory):
    """A run directory holding only a coach's ``actors.json`` (setting 3): what ``deploy`` needs of a run."""
    from robot_helpers import coach_actors_file

    d = tmp_path_factory.mktemp("run")
    coach_actors_file(d / "actors.json", setting=3)
    return d

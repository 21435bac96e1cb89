"""The robot link under a protocol fuzzer (hypothesis, fixed seed, bounded time): robot-sim and the deploy runtime.

The strategies, the raw client, the fake robot and the invariants are in ``tests/fuzz_link.py``
(``benchmarks/fuzz_robot_link.py --minutes 10`` runs the same cases for longer, with fresh seeds).
Invariants: no crash (the robot serves every session, the controller always returns exit code
0 or 3 with a strict-JSON summary); with the drive on, no angle outside the patient's range and
no speed over the limit (beyond one servo sample); every fault that breaks a rule a protective
stop within its stated time; the session log whole and regular up to the fault.
"""

import pytest
from hypothesis import HealthCheck, given, settings

from fuzz_link import (FrameWatch, ServoWatch, Stats, controller_cases, fuzz_server, robot_cases, run_controller_case,
                       run_robot_case)
from robot_helpers import ROBOT_ENDS, coach_actors_file, robot_end_args, robot_server

pytestmark = pytest.mark.timeout(120)

FUZZ = dict(derandomize=True, deadline=None, database=None, print_blob=True,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                   HealthCheck.data_too_large])


@pytest.fixture(scope="module", params=ROBOT_ENDS)
def robot(request):
    """The robot under test, each end: in-process (its servo watched sample by sample) or the C++ end (on the wire)."""
    robot_end_args(request.param)
    watch = (ServoWatch() if request.param == "python" else FrameWatch()).install()
    srv = fuzz_server(robot_server(request.param))
    yield srv, watch
    srv.stop()
    watch.uninstall()


@pytest.fixture(scope="module")
def actors_path(tmp_path_factory):
    return coach_actors_file(tmp_path_factory.mktemp("fuzz") / "actors.json", setting=3)


@settings(max_examples=60, **FUZZ)
@given(case=robot_cases())
def test_fuzzed_robot_keeps_its_invariants(robot, case):
    srv, watch = robot
    run_robot_case(srv, watch, case, Stats())


@settings(max_examples=70, **FUZZ)
@given(case=controller_cases())
def test_fuzzed_controller_keeps_its_invariants(actors_path, tmp_path_factory, case):
    run_controller_case(actors_path, tmp_path_factory.getbasetemp(), case, Stats())

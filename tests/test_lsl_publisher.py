"""The LSL publishing thread: a push whose outlet blocks never blocks the caller; drops are counted.

A test double stands in for the pylsl outlet here (its ``push_sample`` blocks until the test lets
it go); ``tests/test_lsl.py`` publishes through real outlets and ``benchmarks/bench_soak.py`` stalls
a real consumer.
"""

import threading

import pytest

from workbench.robot.lsl import OutletPublisher

DEADLINE_S = 30.0


class BlockingOutlet:
    """An outlet whose pushes wait for :attr:`release`; :attr:`entered` is set by the first push."""

    def __init__(self):
        self.entered = threading.Event()
        self.release = threading.Event()
        self.samples = []

    def push_sample(self, values, time_s):
        self.entered.set()
        assert self.release.wait(DEADLINE_S), "the test never released the outlet"
        self.samples.append((list(values), time_s))


class FailingOutlet:
    def push_sample(self, values, time_s):
        raise RuntimeError("outlet gone")


def test_a_blocked_outlet_does_not_block_the_caller_and_drops_are_counted():
    capacity = 8
    pub = OutletPublisher(capacity)
    outlet = BlockingOutlet()
    assert pub.put(outlet, "pedal", [0.0], 0.0)
    assert outlet.entered.wait(DEADLINE_S)          # the publishing thread now waits in the outlet's push
    # the caller goes on: every put returns at once, the queue takes `capacity`, the rest are dropped
    accepted = [pub.put(outlet, "pedal", [float(k)], 0.01 * k) for k in range(1, 101)]
    assert accepted == [True] * capacity + [False] * (100 - capacity)
    assert pub.dropped == {"pedal": 100 - capacity}
    assert pub.drop_runs == [{"stream": "pedal", "first_time_s": 0.01 * (capacity + 1), "last_time_s": 1.0,
                              "samples": 100 - capacity}]
    assert pub.pushed == {}                          # nothing has gone out yet
    outlet.release.set()
    assert pub.close(timeout_s=DEADLINE_S)
    # what was queued went out, in order, with its own time stamp
    assert outlet.samples == [([float(k)], 0.01 * k) for k in range(capacity + 1)]
    assert pub.pushed == {"pedal": capacity + 1}
    assert not pub.put(outlet, "pedal", [1.0], 2.0)  # after close: dropped, counted
    assert pub.dropped == {"pedal": 100 - capacity + 1}


def test_a_new_run_of_drops_starts_after_a_sample_gets_through():
    pub = OutletPublisher(1)
    outlet = BlockingOutlet()
    pub.put(outlet, "markers", ["a"], 0.0)
    assert outlet.entered.wait(DEADLINE_S)
    assert pub.put(outlet, "markers", ["b"], 1.0)    # queued
    assert not pub.put(outlet, "markers", ["c"], 2.0)
    assert not pub.put(outlet, "decisions", [1.0], 2.5)
    outlet.release.set()
    assert pub.close(timeout_s=DEADLINE_S)
    assert pub.dropped == {"markers": 1, "decisions": 1}
    assert [(r["stream"], r["first_time_s"], r["samples"]) for r in pub.drop_runs] == [("markers", 2.0, 1),
                                                                                       ("decisions", 2.5, 1)]
    assert pub.pushed == {"markers": 2}


def test_close_gives_up_on_an_outlet_that_never_returns():
    pub = OutletPublisher(4)
    outlet = BlockingOutlet()
    pub.put(outlet, "pedal", [0.0], 0.0)
    assert outlet.entered.wait(DEADLINE_S)
    for k in range(1, 5):
        assert pub.put(outlet, "pedal", [float(k)], float(k))
    assert not pub.close(timeout_s=0.05)             # the push is still blocked: the queued four are lost
    assert pub.dropped == {"pedal": 4}
    outlet.release.set()                             # let the daemon thread end


def test_a_failing_outlet_is_reported_not_raised():
    pub = OutletPublisher(4)
    assert pub.put(FailingOutlet(), "pedal", [0.0], 0.0)
    assert pub.close(timeout_s=DEADLINE_S)
    assert pub.errors == ["pedal: RuntimeError: outlet gone"] and pub.pushed == {}


def test_capacity_must_be_positive():
    with pytest.raises(ValueError, match="capacity"):
        OutletPublisher(0)


def test_session_streams_count_through_a_stalled_outlet_and_after_close():
    """The deployment's outlets (real pylsl) behind a blocked one: pushes return, drops are counted per stream."""
    import os
    import uuid

    from lsl_fixtures import LSL_API_CFG

    assert os.environ["LSLAPICFG"] == str(LSL_API_CFG)      # loopback only, before pylsl is imported
    pytest.importorskip("pylsl")
    from workbench.robot import lsl as wlsl

    streams = wlsl.SessionStreams(subject="s", setting=1, run="r", session_file=f"p-{uuid.uuid4().hex}.csv",
                                  sensor_rate_hz=100.0, decision_rate_hz=10.0, capacity=4)
    blocked = BlockingOutlet()
    streams._outlets[wlsl.PEDAL_STREAM] = blocked
    streams.push_pedal([0.0] * len(wlsl.PEDAL_CHANNELS), 0.0)
    assert blocked.entered.wait(DEADLINE_S)
    for k in range(1, 11):
        streams.push_pedal([float(k)] * len(wlsl.PEDAL_CHANNELS), 0.01 * k)
    streams.marker("session_end", 0.2)               # queued behind the blocked pedal samples: dropped too
    assert streams.dropped == {wlsl.PEDAL_STREAM: 6, wlsl.DECISIONS_STREAM: 0, wlsl.MARKERS_STREAM: 1}
    blocked.release.set()
    streams.close(linger_s=0.0)
    assert streams.pushed == {wlsl.PEDAL_STREAM: 5, wlsl.DECISIONS_STREAM: 0, wlsl.MARKERS_STREAM: 0}
    assert [t for _, t in blocked.samples] == [0.0, 0.01, 0.02, 0.03, 0.04]
    assert [r["stream"] for r in streams.drop_runs] == [wlsl.PEDAL_STREAM, wlsl.MARKERS_STREAM]

"""The XCP master's start (hil_scripts.xcp.script.wait_for_slave): answers to CONNECTs that
timed out there, arriving late (a slow host, the TCG guest), are dropped before the script
runs, so that pyxcp, which queues responses without matching them to requests, does not take
one as the answer to a later command. Simulated time: the module's clock and sleep are a
fake's, which delivers the late answers at set times."""
from __future__ import annotations

import threading
from collections import deque

from hil_scripts.xcp import script


class FakeTime:
    def __init__(self, transport, arrivals):
        self.t, self.transport, self.arrivals = 0.0, transport, sorted(arrivals)

    def monotonic(self):
        return self.t

    def sleep(self, dt):
        self.t += dt
        while self.arrivals and self.arrivals[0] <= self.t:
            self.arrivals.pop(0)
            self.transport.resQueue.append(b"\xff\x05\xc0\x08\x08\x00\x01\x01")


class Transport:
    def __init__(self):
        self.resQueue, self.resQueue_condition = deque(), threading.Condition()


def run(monkeypatch, arrivals, **kw):
    t = Transport()
    clock = FakeTime(t, arrivals)
    monkeypatch.setattr(script, "time", clock)
    return script.drop_late_answers(t, **kw), t, clock


def test_late_answers_within_the_quiet_period_of_each_other_are_all_dropped(monkeypatch):
    # answers 0.2 s apart (the retry period), the TCU's step under TCG adding jitter
    n, t, clock = run(monkeypatch, [0.05, 0.3, 0.7])
    assert n == 3 and not t.resQueue
    assert 0.7 + 0.5 <= clock.t < 0.7 + 0.5 + 0.05  # still for 0.5 s after the last, then done


def test_nothing_late_costs_the_quiet_period_only(monkeypatch):
    n, t, clock = run(monkeypatch, [])
    assert n == 0 and 0.5 <= clock.t < 0.55


def test_an_answer_after_the_quiet_period_is_not_waited_for(monkeypatch):
    n, t, clock = run(monkeypatch, [0.1, 2.0])
    assert n == 1 and clock.t < 1.0
    clock.sleep(1.5)
    assert len(t.resQueue) == 1  # a command's own answer, later, is left alone


def test_a_slave_that_never_goes_quiet_is_given_up_on(monkeypatch):
    n, t, clock = run(monkeypatch, [0.1 * i for i in range(1, 200)], limit_s=3.0)
    assert 3.0 <= clock.t < 3.05 and n == 30 and not t.resQueue


class WallClock:
    def __init__(self):
        self.t = 0.0

    def monotonic(self):
        return self.t

    def sleep(self, dt):
        self.t += dt


def test_wait_gives_up_on_a_stopped_clock_not_on_a_slow_one(monkeypatch):
    """`wait T` (Session.wait_until): a TCU stepping 10 times a wall second (lockstep under
    TCG) reaches 2.2 s after 220 s of wall time, more than the 120 s bound; that is a wait,
    not a failure. A clock that stops for 120 s is."""
    import pytest

    from hil_scripts.xcp import session as sess
    wall = WallClock()
    monkeypatch.setattr(sess, "time", wall)
    s = sess.Session.__new__(sess.Session)
    s.daq_names = []
    s.sim_time_s = lambda: int(wall.t * 10) * 1e-3  # 10 steps a wall second
    assert s.wait_until(2.2) >= 2.2 and 219 < wall.t < 221
    s.sim_time_s = lambda: min(int(wall.t * 10), 3000) * 1e-3  # stops at 3.0 s (wall 300 s)
    with pytest.raises(TimeoutError, match="stopped at 3 s"):
        s.wait_until(5.0)
    assert 419 < wall.t < 421

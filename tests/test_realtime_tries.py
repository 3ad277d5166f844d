"""How a realtime test retries (tests/realtime.py): a second miss in runs the host did not
disturb fails the test, misses in disturbed runs are tried again up to HOST_TRIES, the tries
are recorded on it, and the loop's own overruns over the budget are a miss."""
from __future__ import annotations

import pytest

from tests.realtime import (DISTURBED_PAUSE_US, HOST_TRIES, MAX_MISSES, OVERRUN_BUDGET, PROPERTY,
                            Disturbance, host_disturbance, loop_misses, retry)


class _Node:
    def __init__(self):
        self.user_properties = []


class _Request:
    def __init__(self):
        self.node = _Node()


def _no_wait():
    return {"calm": True, "waited_s": 0.0}


def _attempts(outcomes):
    """attempt(i) giving the i-th of outcomes: a list of misses (empty: a pass)."""
    return lambda i: (f"run {i}", outcomes[i - 1])


def test_a_pass_after_one_miss_passes_and_reports_the_miss():
    req = _Request()
    assert retry(req, calm=_no_wait, attempt=_attempts([["timeouts {'PLANT_Speeds': 1}"], []])) == "run 2"
    (name, tries), = req.node.user_properties
    assert name == PROPERTY and [t["missed"] for t in tries] == [["timeouts {'PLANT_Speeds': 1}"], []]


def test_a_second_miss_fails_even_if_a_later_try_would_pass():
    req = _Request()
    with pytest.raises(pytest.fail.Exception, match="2 tries missed"):
        retry(req, calm=_no_wait, attempt=_attempts([["a"], ["b"], []]))
    (_, tries), = req.node.user_properties
    assert len(tries) == MAX_MISSES + 1 == 2  # the third try is never run


def _loop(overruns=0, off=0, total_ms=0.5, max_us=300.0, ticks=8000):
    return {"overruns": overruns, "overruns_off_cpu": off, "ticks": ticks, "period_us": 1000.0,
            "off_cpu": {"total_ms": total_ms, "max_us": max_us}}


def test_own_overruns_over_the_budget_are_a_miss():
    ok = {"loop": {**_loop(OVERRUN_BUDGET), "plant": _loop()}}
    assert loop_misses(ok) == []
    over = {"loop": {**_loop(), "plant": _loop(OVERRUN_BUDGET + 1)}}
    assert loop_misses(over) == [f"plant overruns {OVERRUN_BUDGET + 1} (0 explained off CPU) > {OVERRUN_BUDGET}"]
    # overruns the time off the CPU explains are not the loop's own
    assert loop_misses({"loop": {**_loop(OVERRUN_BUDGET + 20, 20), "plant": _loop()}}) == []
    assert loop_misses({"loop": {**_loop(OVERRUN_BUDGET + 20, 19), "plant": _loop()}})[0].startswith("TCU overruns")
    assert loop_misses({"loop": {}}) == [f"TCU overruns None (None explained off CPU) > {OVERRUN_BUDGET}",
                                         f"plant overruns None (None explained off CPU) > {OVERRUN_BUDGET}"]


def test_host_disturbance_is_a_long_pause_or_a_share_of_the_run():
    assert host_disturbance({"loop": {**_loop(), "plant": _loop()}}) == []
    long = host_disturbance({"loop": {**_loop(max_us=DISTURBED_PAUSE_US + 1), "plant": _loop()}})
    assert len(long) == 1 and long[0].startswith("host: TCU") and isinstance(long[0], Disturbance)
    share = host_disturbance({"loop": {**_loop(), "plant": _loop(total_ms=81.0, ticks=8000)}})
    assert len(share) == 1 and share[0].startswith("host: plant")
    assert host_disturbance(None) == [] and host_disturbance({"loop": {}}) == []


def test_misses_in_disturbed_runs_are_tried_again_and_reported():
    host = Disturbance("host: TCU kept off its CPU 300 ms")
    req = _Request()
    assert retry(req, calm=_no_wait, attempt=_attempts([["a", host], ["b", host], ["c", host], []])) == "run 4"
    (_, tries), = req.node.user_properties
    assert [bool(t["host"]) for t in tries] == [True, True, True, False]
    assert [t["missed"] for t in tries] == [["a"], ["b"], ["c"], []]
    # a disturbance beside no miss is a pass
    assert retry(_Request(), calm=_no_wait, attempt=_attempts([[host]])) == "run 1"


def test_every_try_disturbed_still_fails():
    host = Disturbance("host: plant kept off its CPU 900 ms")
    req = _Request()
    with pytest.raises(pytest.fail.Exception, match=f"{HOST_TRIES} tries missed \\(0 in runs the host did not disturb"):
        retry(req, calm=_no_wait, attempt=_attempts([["m", host]] * (HOST_TRIES + 1)))
    (_, tries), = req.node.user_properties
    assert len(tries) == HOST_TRIES


def test_undisturbed_misses_still_fail_between_disturbed_ones():
    host = Disturbance("host: x")
    req = _Request()
    with pytest.raises(pytest.fail.Exception, match="3 tries missed \\(2 in runs the host did not disturb"):
        retry(req, calm=_no_wait, attempt=_attempts([["a"], ["b", host], ["c"], []]))


def test_calm_wait_only_after_a_disturbed_try_and_recorded():
    host = Disturbance("host: x")
    calls = []

    def calm():
        calls.append(1)
        return {"calm": True, "waited_s": 4.0, "off_ms": 1.0}
    req = _Request()
    assert retry(req, calm=calm, attempt=_attempts([["a"], ["b", host], []])) == "run 3"
    (_, tries), = req.node.user_properties
    assert len(calls) == 1 and [t["host_before"] for t in tries] == [None, None, calls and {
        "calm": True, "waited_s": 4.0, "off_ms": 1.0}]


def test_wait_for_calm_host_probes_until_calm(monkeypatch):
    import tests.host_probe as hp
    from tests.realtime import wait_for_calm_host
    states = iter([{"seconds": 2.0, "off_ms": 300.0, "longest_us": 5000.0},
                   {"seconds": 2.0, "off_ms": 5.0, "longest_us": 2500.0},  # a long tick: not calm
                   {"seconds": 2.0, "off_ms": 5.0, "longest_us": 900.0}])
    monkeypatch.setattr(hp, "host_state", lambda s=2.0: next(states))
    st = wait_for_calm_host(60.0)
    assert st["calm"] and st["off_ms"] == 5.0 and st["longest_us"] == 900.0
    monkeypatch.setattr(hp, "host_state", lambda s=2.0: {"seconds": 2.0, "off_ms": 300.0, "longest_us": 5000.0})
    st = wait_for_calm_host(0.0)  # never calm: gives up after the first probe, saying so
    assert not st["calm"]


def test_host_probe_measures_time_off_the_cpu():
    from tests.host_probe import host_state
    st = host_state(0.3)
    assert st["seconds"] == 0.3 and 0.0 <= st["off_ms"] <= 300.0 and 0.0 <= st["longest_us"] <= 300_000.0

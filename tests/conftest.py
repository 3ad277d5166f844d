"""Compile (or load from the numba cache) the compiled cores once, before any test: a test
must never time its first call's compilation (hypothesis deadlines), and the processes the
tests start then load from the cache instead of compiling side by side.

Hypothesis runs without its per-example deadline (200 ms): the suite's two workers and a busy
machine stretch an example past it, which says nothing about the code under test.

At the end of the session, every realtime test's tries (tests/realtime.py) are listed."""
from __future__ import annotations

from hypothesis import settings

from tests.realtime import PROPERTY

settings.register_profile("suite", deadline=None)
settings.load_profile("suite")

_TRIES: list[tuple[str, list[dict]]] = []


def pytest_configure(config):
    from hil_scripts.sim.warm import warm_cores
    warm_cores(driver=True)


def pytest_runtest_logreport(report):
    if report.when == "call":
        for name, value in report.user_properties:
            if name == PROPERTY:
                _TRIES.append((report.nodeid, value))


def pytest_terminal_summary(terminalreporter):
    if not _TRIES:
        return
    tr = terminalreporter
    tr.section("realtime tries")
    runs = sum(len(t) for _, t in _TRIES)
    missed = sum(1 for _, t in _TRIES for x in t if x["missed"])
    host = sum(1 for _, t in _TRIES for x in t if x["missed"] and x.get("host"))
    tr.write_line(f"{len(_TRIES)} realtime tests, {runs} runs, {missed} missed "
                  f"({host} of them in runs the host disturbed)")
    for nodeid, tries in _TRIES:
        verdict = "ok" if tries and not tries[-1]["missed"] else "FAILED"
        tr.write_line(f"{verdict:6s} {len(tries)} tr{'y' if len(tries) == 1 else 'ies'}  {nodeid}")
        for t in tries:
            if t["missed"]:
                tr.write_line(f"         try {t['try']} missed: {'; '.join(t['missed'])}")
            if t.get("host_before"):
                b = t["host_before"]
                tr.write_line(f"         before try {t['try']}: waited {b.get('waited_s')} s for a calm host "
                              f"({'calm' if b.get('calm') else 'not calm'}: probe off CPU {b.get('off_ms')} ms "
                              f"in {b.get('seconds')} s, longest {b.get('longest_us')} us)")
            if t.get("missed") and t.get("host"):
                tr.write_line(f"           {'; '.join(t['host'])}")

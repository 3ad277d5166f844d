"""numba checks a cached function only against its own file; dbc.numba_cache drops a module's
cache entries when a source file its compiled functions call into changed."""
from __future__ import annotations

from dbc.numba_cache import drop_stale


def test_cache_entries_are_dropped_when_a_dependency_changes(tmp_path):
    mod, dep = tmp_path / "core.py", tmp_path / "helper.py"
    mod.write_text("x = 1\n")
    dep.write_text("y = 1\n")
    cache = tmp_path / "__pycache__"
    cache.mkdir()
    entries = [cache / "core.step-10.py311.nbi", cache / "core.step-10.py311.1.nbc"]
    other = cache / "helper.f-3.py311.nbi"
    for e in (*entries, other):
        e.write_text("compiled")
    assert drop_stale(str(mod), [str(dep)])  # no digest yet: dropped, digest written
    assert not any(e.exists() for e in entries) and other.exists()
    for e in entries:
        e.write_text("compiled")
    assert not drop_stale(str(mod), [str(dep)])  # unchanged: kept
    assert all(e.exists() for e in entries)
    dep.write_text("y = 2\n")
    assert drop_stale(str(mod), [str(dep)])  # the dependency changed: dropped
    assert not any(e.exists() for e in entries)


def test_a_run_warms_the_cores_only_when_their_stamp_does_not_match(tmp_path, monkeypatch):
    """`tcu-hil run` loads the cores before its nodes start only when no earlier warm of the
    same sources, versions and CPU left its stamp (hil_scripts.sim.warm)."""
    from hil_scripts.sim import warm
    from plant_emulator import core as plant_core
    from tcu import core as tcu_core
    for d in warm._SOURCE_DIRS:
        (tmp_path / "src" / d).mkdir(parents=True)
        (tmp_path / "src" / d / "m.py").write_text("x = 1\n")
    monkeypatch.setattr(warm, "_ROOT", tmp_path / "src")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("NUMBA_CPU_NAME", raising=False)
    calls = []
    monkeypatch.setattr(plant_core, "warm_up", lambda: calls.append("plant"))
    monkeypatch.setattr(tcu_core, "warm_up", lambda: calls.append("tcu"))
    warm.warm_cores(if_stale=True)  # no stamp yet
    assert calls == ["plant", "tcu"] and (tmp_path / "cache" / "warm-cores.stamp").exists()
    assert warm.warm_cores(if_stale=True) == 0.0 and len(calls) == 2  # stamp matches: skipped
    warm.warm_cores()  # asked for: warms whatever the stamp says
    assert len(calls) == 4
    (tmp_path / "src" / "tcu" / "m.py").write_text("x = 2\n")  # a source changed
    warm.warm_cores(if_stale=True)
    assert len(calls) == 6
    monkeypatch.setenv("NUMBA_CPU_NAME", "generic")  # another target (the guest's)
    warm.warm_cores(if_stale=True)
    assert len(calls) == 8
    assert warm.warm_cores(if_stale=True) == 0.0 and len(calls) == 8

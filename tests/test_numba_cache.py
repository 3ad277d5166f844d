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

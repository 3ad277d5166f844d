"""Keep numba's on-disk cache honest across modules.

numba checks a cached function against its own source file only: when a compiled function
calls one from another module that changed, the cache still hands out the old machine code.
`drop_stale(module_file, sources)` is called at the top of a module with compiled functions,
before any of them runs. It keeps a digest of the other source files those functions call
into next to numba's cache, and drops the module's cache entries when the digest changed,
so they compile again against the current code.
"""
from __future__ import annotations

import hashlib
from pathlib import Path


def drop_stale(module_file: str, sources: list[str]) -> bool:
    """True when the module's cache entries were dropped (or there were none to keep)."""
    here = Path(module_file)
    cache = here.parent / "__pycache__"
    digest = hashlib.sha256()
    for src in sorted(sources):
        digest.update(Path(src).read_bytes())
    stamp = cache / f"{here.stem}.deps"
    want = digest.hexdigest()
    try:
        if stamp.read_text() == want:
            return False
    except OSError:
        pass
    try:
        cache.mkdir(exist_ok=True)
        for entry in cache.glob(f"{here.stem}.*.nb[ic]"):
            entry.unlink(missing_ok=True)
        stamp.write_text(want)
    except OSError:  # a read-only install: numba then does not cache either
        pass
    return True

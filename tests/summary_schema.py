"""docs/summary.md as data: which keys a run's and a review's summary.json must have (and may
have), so that a test can hold a summary against the document."""
from __future__ import annotations

import re
from pathlib import Path

DOC = Path(__file__).resolve().parents[1] / "docs" / "summary.md"


def _sections() -> dict[str, list[list[str]]]:
    """Table rows (cells) under each ``## `` heading."""
    out: dict[str, list[list[str]]] = {}
    head = None
    for line in DOC.read_text().splitlines():
        if line.startswith("## "):
            head = line[3:].strip()
            out[head] = []
        elif head and line.startswith("| `"):
            out[head].append([c.strip() for c in line.strip().strip("|").split("|")])
    return out


def _keys(cell: str) -> list[str]:
    return re.findall(r"`([A-Za-z_0-9.]+)`", cell)


def documented(section: str, mode: str) -> tuple[set[str], set[str]]:
    """(keys always present, keys that may be present) in ``section`` for ``mode`` (run or
    review). A row whose "in" cell is a bracketed condition may be absent."""
    always, maybe = set(), set()
    for cells in _sections()[section]:
        keys = _keys(cells[0])
        where = cells[1] if len(cells) > 2 else "both"
        cond = where.startswith("*")
        where = where.strip("*").split("(")[0].strip()
        if where in ("both", mode):
            (maybe if cond else always).update(keys)
    return always, always | maybe


def check(summary: dict, mode: str) -> None:
    """AssertionError naming every key that is missing or not in the document."""
    problems = []

    def held(section, keys, label):
        always, allowed = documented(section, mode)
        if missing := always - set(keys):
            problems.append(f"{label}: documented but missing {sorted(missing)}")
        if extra := set(keys) - allowed:
            problems.append(f"{label}: not in docs/summary.md {sorted(extra)}")

    held("Top level", summary, "top level")
    for sh in summary["shifts"]:
        top = documented("Top level", mode)[1]
        held("Each entry of `shifts`", set(sh) - top, "shift entry")
    for f in summary["faults"]:
        held("Each entry of `faults`", f, "fault entry")
    if "cycle" in summary:
        held("`cycle`", summary["cycle"], "cycle")
    if "loop" in summary:
        allowed = documented("`loop`", mode)[1]
        for label, lp in (("loop", summary["loop"]), ("loop.plant", summary["loop"].get("plant") or {})):
            if extra := set(lp) - allowed:
                problems.append(f"{label}: not in docs/summary.md {sorted(extra)}")
    assert not problems, "; ".join(problems)

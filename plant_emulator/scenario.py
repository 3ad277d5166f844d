"""Scenario files: TOML, one table per PlantParams section, keys = field names.

``load_scenario("nominal")`` loads the shipped ``plant_emulator/scenarios/nominal.toml``;
anything that is not a shipped name is a path.  Keys not given keep the PlantParams
defaults.  Every problem raises ScenarioError with one line naming file and key.
"""
from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

from .params import SECTIONS, PlantParams, check_value, validate

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"


def _k(name: str) -> str:
    """A TOML key or section name for a one-line message (control characters escaped)."""
    return name if name.isprintable() else name.encode("unicode_escape").decode("ascii")


class ScenarioError(ValueError):
    """A scenario file could not be loaded; the message is one line."""


def list_scenarios() -> list[str]:
    """Names of the shipped scenarios (nominal, heavy, light first)."""
    names = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
    pref = [n for n in ("nominal", "heavy", "light") if n in names]
    return pref + [n for n in names if n not in pref]


def _resolve(name_or_path) -> Path:
    s = str(name_or_path)
    if isinstance(name_or_path, str) and "/" not in s and not s.endswith(".toml"):
        cand = SCENARIO_DIR / f"{s}.toml"
        if cand.is_file():
            return cand
    p = Path(name_or_path)
    if p.is_file():
        return p
    raise ScenarioError(f"scenario {s!r}: no such shipped scenario "
                        f"({', '.join(list_scenarios())}) and no file {s}")


def parse_scenario(data: dict, label: str, default_name: str = "scenario") -> PlantParams:
    """Build PlantParams from an already parsed TOML mapping (label names the source)."""
    base = PlantParams()
    kwargs = {}
    name = data.get("name", default_name)
    if not isinstance(name, str):
        raise ScenarioError(f"scenario {label}: 'name' must be a string, got {name!r}")
    for sec, table in data.items():
        if sec == "name":
            continue
        if sec not in SECTIONS:
            raise ScenarioError(f"scenario {label}: unknown section [{_k(sec)}] "
                                f"(known sections: {', '.join(SECTIONS)})")
        if not isinstance(table, dict):
            raise ScenarioError(f"scenario {label}: '{sec}' must be a table [{sec}], got {table!r}")
        obj = getattr(base, sec)
        flds = {f.name: f for f in dataclasses.fields(obj)}
        changes = {}
        for key, val in table.items():
            if key not in flds:
                raise ScenarioError(f"scenario {label}: unknown key '{sec}.{_k(key)}' "
                                    f"(known keys in [{sec}]: {', '.join(flds)})")
            check = flds[key].metadata.get("check", "any")
            exp = check_value(check, val)
            if exp is not None:
                raise ScenarioError(f"scenario {label}: '{sec}.{key}' must be {exp}, got {val!r}")
            if check == "table":
                val = tuple(float(v) for v in val)
            elif check != "int_pos":
                val = float(val)
            changes[key] = val
        kwargs[sec] = dataclasses.replace(obj, **changes)
    params = PlantParams(name=name, **kwargs)
    problems = validate(params)
    if problems:
        key, msg = problems[0]
        raise ScenarioError(f"scenario {label}: '{key}' {msg}")
    return params


def load_scenario(name_or_path: str | Path) -> PlantParams:
    """Load a shipped scenario by name (nominal, heavy, light) or a TOML file by path."""
    path = _resolve(name_or_path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"scenario {path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"scenario {path}: not UTF-8 text: {exc.reason} at byte {exc.start}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"scenario {path}: TOML syntax error: {exc}") from None
    return parse_scenario(data, str(path), default_name=path.stem)

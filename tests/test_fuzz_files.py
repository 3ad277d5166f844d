"""Fuzzing the file inputs : arbitrary scenario and calibration files are
either loaded or rejected with a clear error.

* ``load_scenario(path)`` returns PlantParams or raises ScenarioError, one line, naming the
  file; never any other exception. Accepted params build a Plant that steps without raising
  and with finite outputs.
* ``load_calibration(path)`` returns a Calibration or raises CalibrationError (same rules);
  an accepted calibration builds TcuLogic for every controller and steps it without raising,
  with finite valve currents inside its own current range.

Documents are generated from the real sections and keys (values perturbed, wrong types, NaN,
inf, negative, huge, strings, dates, nested tables, arrays of wrong length or order) plus junk
sections/keys, and also as mutated shipped files and raw bytes / unicode.
"""
from __future__ import annotations

import dataclasses
import json
import math
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from plant_emulator import Plant, ScenarioError, load_scenario
from plant_emulator.params import SECTIONS, PlantParams
from plant_emulator.plant import ValveCommand
from plant_emulator.scenario import SCENARIO_DIR
from tcu.calibration import DEFAULT_CALIBRATION_PATH, Calibration, CalibrationError, load_calibration
from tcu.logic import TcuInputs, TcuLogic

FUZZ = settings(max_examples=150, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
TMP = Path(tempfile.mkdtemp(prefix="fuzz_files_"))


# --- a small TOML writer (values may be anything tomllib can give back) ---------------------
class Raw(str):
    """A literal TOML token, written as is (dates, nan, inf, malformed bits)."""


def _key(k: str) -> str:
    return k if k.replace("_", "").isalnum() and k.isascii() and k else json.dumps(k, ensure_ascii=False)


def _val(v) -> str:
    if isinstance(v, Raw):
        return str(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_val(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_val(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def to_toml(doc: dict) -> str:
    top = [f"{_key(k)} = {_val(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    secs = []
    for k, v in doc.items():
        if isinstance(v, dict):
            secs.append(f"[{_key(k)}]")
            secs += [f"{_key(kk)} = {_val(vv)}" for kk, vv in v.items()]
    return "\n".join(top + secs) + "\n"


# --- value strategies ----------------------------------------------------------------------
TEXT = st.characters(blacklist_categories=("Cs",))  # no lone surrogates (not encodable)
SCALARS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-10**20, 10**20).filter(lambda i: -2**63 <= i < 2**63),
    st.booleans(),
    st.text(TEXT, max_size=8),
    st.sampled_from([Raw("1979-05-27"), Raw("07:32:00"), Raw("1979-05-27T07:32:00Z"), Raw("-0.0"), Raw("+inf")]),
)
JUNK_VALUE = st.recursive(SCALARS, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(TEXT, max_size=5), inner, max_size=3)), max_leaves=6)


def perturbed(default):
    """Values near a key's default (so that many documents are accepted), or junk."""
    if isinstance(default, bool):
        return st.one_of(st.booleans(), JUNK_VALUE)
    if isinstance(default, int):
        return st.one_of(st.integers(-3, 3 * default + 3), st.just(default), st.sampled_from([0, 10**6, 2**62]),
                         JUNK_VALUE)
    if isinstance(default, float):
        factors = st.sampled_from([1.0, 1.0, 0.5, 2.0, 1.1, 0.9, 0.0, -1.0, 10.0, 1e-6, 1e6, 1e300])
        near = factors.map(lambda f: default * f)
        return st.one_of(near, near, near, st.just(default + 1.0), st.floats(-1e4, 1e4), JUNK_VALUE)
    if isinstance(default, tuple):
        n = len(default)
        same = st.lists(st.floats(-1e3, 1e3), min_size=n, max_size=n)
        scaled = st.sampled_from([1.0, 0.5, 2.0, -1.0, 0.0, 1e300]).map(lambda f: [v * f for v in default])
        return st.one_of(st.just(list(default)), scaled, same.map(sorted), same,
                         st.lists(st.floats(allow_nan=True), max_size=n + 2), st.permutations(list(default)),
                         JUNK_VALUE)
    return JUNK_VALUE


def section_defaults(obj) -> dict:
    return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}


SCENARIO_SECTIONS = {sec: section_defaults(getattr(PlantParams(), sec)) for sec in SECTIONS}
CAL_SECTIONS = {f.name: section_defaults(getattr(Calibration(), f.name))
                for f in dataclasses.fields(Calibration) if f.name != "source"}


@st.composite
def documents(draw, sections: dict, top_keys=()):
    doc = {}
    for k in (draw(st.lists(st.sampled_from(top_keys), max_size=1, unique=True)) if top_keys else ()):
        doc[k] = draw(st.one_of(st.text(TEXT, max_size=10), st.text(TEXT, max_size=10), JUNK_VALUE))
    for sec in draw(st.lists(st.sampled_from(sorted(sections)), max_size=4, unique=True)):
        keys = sections[sec]
        table = {}
        for key in draw(st.lists(st.sampled_from(sorted(keys)), max_size=4, unique=True)):
            table[key] = draw(perturbed(keys[key]))
        if draw(st.integers(0, 9)) == 0:
            table[draw(st.text(TEXT, min_size=1, max_size=6))] = draw(SCALARS)  # junk key
        doc[sec] = table if draw(st.integers(0, 14)) else draw(SCALARS)  # now and then not a table
    if draw(st.integers(0, 9)) == 0:
        doc[draw(st.text(TEXT, min_size=1, max_size=6))] = draw(st.one_of(JUNK_VALUE, st.just({"a": 1})))
    return doc


def mutated(path: Path):
    text = path.read_text()
    return st.tuples(st.integers(0, len(text)), st.integers(0, 20), st.text(TEXT, max_size=10)).map(
        lambda t: text[:t[0]] + t[2] + text[t[0] + t[1]:])


def file_contents(sections, shipped: Path, top_keys=()):
    """bytes or str to write: generated documents (mostly), mutated shipped file, raw junk."""
    return st.one_of(
        documents(sections, top_keys).map(to_toml), documents(sections, top_keys).map(to_toml),
        mutated(shipped), st.text(TEXT, max_size=60), st.binary(max_size=60),
    )


_counter = [0]


def write(content) -> Path:
    _counter[0] += 1
    p = TMP / f"case_{_counter[0]}.toml"
    if isinstance(content, bytes):
        p.write_bytes(content)
    else:
        p.write_text(content, encoding="utf-8", errors="surrogatepass")
    return p


def assert_clear(exc: Exception, path: Path):
    msg = str(exc)
    assert "\n" not in msg and "\r" not in msg, msg
    assert str(path) in msg, msg


# --- scenario files ------------------------------------------------------------------------
def check_scenario_file(content):
    path = write(content)
    try:
        params = load_scenario(path)
    except ScenarioError as exc:
        assert_clear(exc, path)
        return None
    assert isinstance(params, PlantParams)
    plant = Plant(params)
    for ia, ib in ((1.0, 0.0), (1.0, 0.5), (0.0, 1.0), (0.3, 0.3), (0.0, 0.0)):
        y = plant.step(ValveCommand(ia, ib))
        for f in ("engine_speed_rad_s", "turbine_speed_rad_s", "output_speed_rad_s", "pressure_a_kpa",
                  "pressure_b_kpa", "vehicle_speed_m_s", "clutch_b_torque_nm"):
            assert math.isfinite(getattr(y, f)), (f, getattr(y, f), params)
    return params


@FUZZ
@given(content=file_contents(SCENARIO_SECTIONS, SCENARIO_DIR / "nominal.toml", ("name",)))
def test_scenario_file_loaded_or_clearly_rejected(content):
    check_scenario_file(content)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(doc=documents(SCENARIO_SECTIONS, ("name",)))
def test_scenario_documents_with_only_real_keys(doc):
    doc = {k: v for k, v in doc.items() if k == "name" or k in SCENARIO_SECTIONS}
    check_scenario_file(to_toml(doc))


def test_scenario_directory_and_undecodable_file_rejected():
    check_scenario_file(b"\xff\xfe[vehicle]\nmass_kg = 1500\n")
    d = TMP / "adir.toml"
    d.mkdir(exist_ok=True)
    try:
        load_scenario(d)
    except ScenarioError as exc:
        assert_clear(exc, d)


# --- calibration files ---------------------------------------------------------------------
def check_calibration_file(content):
    path = write(content)
    try:
        cal = load_calibration(path)
    except CalibrationError as exc:
        assert_clear(exc, path)
        return None
    assert isinstance(cal, Calibration)
    lo, hi = cal.valve.current_min_a, cal.valve.current_max_a
    for kind in ("sf", "ofb", "ofb-int"):
        logic = TcuLogic(cal, kind)
        for k in range(400):
            slip = max(300.0 - 1.2 * max(k - 250, 0), 0.0)
            inp = TcuInputs(t_s=k * cal.timing.sample_s, turbine_speed_rad_s=300.0 + slip, clutch_b_slip_rad_s=slip,
                            engine_speed_rad_s=330.0 + slip, output_speed_rad_s=300.0, throttle_pct=90.0,
                            engine_torque_nm=180.0, pressure_b_kpa=400.0, speeds_valid=k % 97 != 96)
            out = logic.step(inp)
            for v in (out.valve_a_current_a, out.valve_b_current_a):
                assert math.isfinite(v) and lo - 1e-9 <= v <= hi + 1e-9, (kind, k, out, cal)
    return cal


@FUZZ
@given(content=file_contents(CAL_SECTIONS, DEFAULT_CALIBRATION_PATH))
def test_calibration_file_loaded_or_clearly_rejected(content):
    check_calibration_file(content)


def test_calibration_directory_and_undecodable_file_rejected():
    check_calibration_file(b"\xff\xfe[valve]\ntau_cv_s = 0.02\n")
    d = TMP / "cdir.toml"
    d.mkdir(exist_ok=True)
    try:
        load_calibration(d)
    except CalibrationError as exc:
        assert_clear(exc, d)


@settings(max_examples=120, deadline=None, derandomize=True)
@given(doc=documents(CAL_SECTIONS))
def test_calibration_documents_with_only_real_keys(doc):
    check_calibration_file(to_toml({k: v for k, v in doc.items() if k in CAL_SECTIONS}))


# Regressions: each of these was accepted and then raised or gave commands out of range/NaN.
@pytest.mark.parametrize("text", [
    "[design_model]\ngamma = 1e300\n", "[design_model]\ngamma = nan\n", "[observer]\nl1 = nan\n",
    "[timing]\nactuation_delay_samples = -1\n", "[timing]\nactuation_delay_samples = 100000000\n",
    "[valve]\ncurrent_min_a = 2.0\n", "[valve]\ngain_kpa_per_a = 0.0\n", "[clutch_b]\nsurfaces = 0\n",
    "[shift]\nhold_a_current_a = 5.0\n", "[slip_controller]\nkappa1_per_s = inf\n",
    "[torque_converter]\nk_factor_rad_s_per_sqrt_nm = [0,0,0,0,0,0,0,0,0,0,0,0,0,0]\n",
])
def test_unphysical_calibration_rejected(text):
    assert check_calibration_file(text) is None


@pytest.mark.parametrize("text", [
    "[driveline]\ngamma = 5e+299\n", "[driveline]\ncarrier_inertia_kg_m2 = 2e298\n",
    "[integration]\nsubsteps = 100000000\n", "[valve_b]\ndead_time_s = 1e9\n", "[clutch_b]\nmu = [0, 0, 0, 0, 0, -1]\n",
])
def test_unphysical_scenario_rejected(text):
    assert check_scenario_file(text) is None


@pytest.mark.parametrize("text", ['[vehicle]\n"a\\nb" = 1\n', '["x\\ny"]\na = 1\n', '[valve]\n"\\u0085" = 1\n'])
def test_control_characters_in_names_keep_the_message_one_line(text):
    """Regression: a quoted key or section holding a newline made a two-line error."""
    assert check_scenario_file(text) is None and check_calibration_file(text) is None

"""TCU calibration: gains, tables, limits and durations as frozen dataclasses.

Loaded once from a TOML file (``calibration/default.toml`` ships with the package). Every
field carries its unit in its name. A calibration file may give any subset of keys; the
rest keep the shipped defaults. Unknown sections/keys and wrong types are errors that
name the file and the key.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .tables import Table1D

DEFAULT_CALIBRATION_PATH = Path(__file__).parent / "calibration" / "default.toml"


def _k(name: str) -> str:
    """A TOML key or section name for a one-line message (control characters escaped)."""
    return name if name.isprintable() else name.encode("unicode_escape").decode("ascii")


class CalibrationError(ValueError):
    pass


@dataclass(frozen=True)
class DesignModelCal:
    """Nominal driveline the controller was designed on (rigid shaft, no tire slip)."""

    gamma: float = 0.5  # sun/ring teeth ratio
    input_inertia_kg_m2: float = 0.065  # turbine + sun
    ring_inertia_kg_m2: float = 0.015
    carrier_inertia_kg_m2: float = 0.02
    final_drive_ratio: float = 4.0
    wheel_radius_m: float = 0.30
    vehicle_mass_kg: float = 1500.0
    wheel_inertia_kg_m2: float = 1.8  # both driven wheels + half shafts
    rolling_resistance: float = 0.012
    drag_area_m2: float = 0.66  # Cd*A
    air_density_kg_m3: float = 1.2
    gravity_m_s2: float = 9.81


@dataclass(frozen=True)
class ClutchCal:
    radius_m: float
    surfaces: int
    piston_area_m2: float
    spring_force_n: float
    mu_slip_rad_s: tuple[float, ...] = (0.0, 50.0, 100.0, 200.0, 300.0, 400.0)
    mu: tuple[float, ...] = (0.110, 0.117, 0.123, 0.131, 0.136, 0.140)
    mu_static: float = 0.13

    @property
    def mu_table(self) -> Table1D:
        return Table1D(self.mu_slip_rad_s, self.mu, "mu")

    @property
    def kiss_pressure_kpa(self) -> float:
        return self.spring_force_n / self.piston_area_m2 / 1000.0

    def torque_per_kpa_nm(self, mu: float) -> float:
        return mu * self.radius_m * self.surfaces * self.piston_area_m2 * 1000.0


@dataclass(frozen=True)
class ValveCal:
    tau_cv_s: float = 0.020
    gain_kpa_per_a: float = 1500.0
    current_min_a: float = 0.0
    current_max_a: float = 1.0
    line_pressure_kpa: float = 1500.0


@dataclass(frozen=True)
class TorqueConverterCal:
    # K rises toward coupling (SR 1, no torque); beyond 0.94 the points follow the
    # capacity factor 1/K^2 falling linearly to zero at SR = 1.
    speed_ratio: tuple[float, ...] = (0.0, 0.2, 0.4, 0.6, 0.7, 0.8, 0.85, 0.9, 0.94, 0.96, 0.98, 0.99, 0.995, 1.0)
    k_factor_rad_s_per_sqrt_nm: tuple[float, ...] = (16.5, 16.6, 16.9, 17.6, 18.4, 19.9, 21.3, 24.3, 30.0, 36.7,
                                                     52.0, 73.5, 103.9, 1000.0)
    torque_ratio_sr: tuple[float, ...] = (0.0, 0.2, 0.4, 0.6, 0.8, 0.86)
    torque_ratio: tuple[float, ...] = (2.23, 1.95, 1.67, 1.39, 1.11, 1.0)


@dataclass(frozen=True)
class ObserverCal:
    l1: float = -1607.0
    l2: float = -2689.0


@dataclass(frozen=True)
class SlipControllerCal:
    # Gains for ofb-int, the controller the TCU runs. kappa1 is lowered from the paper's 82
    # (and h from an earlier 5000): the plant's drive shaft puts an antiresonance near 75 rad/s
    # above which the clutch-slip loop gain rises ~3x, and with 4-6 ms of valve dead time
    # (unknown to the controller, docs/plant-model.md) kappa1 = 82 made the loop ring at
    # ~145 rad/s over half of the sweep envelope. The integral carries the feedforward
    # mismatch instead. kappa2 (pressure loop) is raised from the paper's 15: kappa2 = 15
    # leaves it slower than the valve itself (1/tau = 50 1/s) and the Fig. 4-6 figures out
    # of reach (paper_gains.toml reproduces those runs). The values of these gains, of the
    # guard's and of the adaptation's are the output of `tcu-hil tune` (default.toml's
    # header has the command; docs/tuning/tune.md the search).
    kappa1_per_s: float = 22.7
    kappa2_per_s: float = 433.0
    h_per_s2: float = 454.0
    # sf and ofb have no integral: with kappa1 = 28 alone they cannot hold the slip against
    # the feedforward mismatch (sf light ended its inertia phase at 0.32 s), so they run a
    # higher proportional gain (the paper's 82 left sf light at the edge of 0.40 +- 0.05 s).
    kappa1_without_integral_per_s: float = 100.0
    # ... and keep the pressure-loop gain and filter they had before ofb-int's third search
    # moved kappa2 and tau2 (with kappa2 400 and tau2 1.66 ms ofb's max error went up 2-3x
    # on the scenarios: the comparison would measure the gains, not the structures).
    kappa2_without_integral_per_s: float = 258.0
    tau2_without_integral_s: float = 0.003
    tau2_s: float = 0.00153  # dynamic-surface filter (eq. 15)
    mu_min: float = 0.05  # floor in the division of eq. (9)
    pressure_des_max_kpa: float = 1500.0
    # Control the state the command will meet: predict slip and pressure over the known
    # bus delay (timing.actuation_delay_samples) with the design model before the law.
    predict_bus_delay: bool = True
    # A speeds sample older than its step (its frame late, lost or rejected on the bus: the
    # node knows by how much, TcuInputs.sample_age_s) is carried to now along the trend of
    # the last two fresh samples, for at most predict_sample_age_max_s; false: held as it
    # came. A held sample costs the heavy shift up to +2.1 rad/s in lockstep, a carried one
    # +0.1 (docs/timing.md, "A late, lost or rejected sample").
    predict_sample_age: bool = True
    predict_sample_age_max_s: float = 0.003
    # The valve dead time ofb-int assumes (none in the paper's model, 0-6 ms in the plant's
    # envelope), in samples: the observer takes the current sent this much earlier, and the
    # prediction above runs over it as well (a Smith predictor on the nominal valve model).
    # 0: the paper's model; sf and ofb always run with 0.
    predict_valve_dead_time_samples: int = 2
    # Limit-cycle guard. The valve's dead time is unknown to the controller (its model has
    # none) and with a fast, strong valve 4-6 ms of it make the pressure loop ring at
    # ~200-250 rad/s. The guard high-passes the commanded current twice (a ramp passes
    # neither), and while the envelope of that exceeds oscillation_threshold_a it lowers
    # kappa2 (gain_scale, from 1 at the inertia-phase start, by detune_rate_per_s down to
    # detune_min), for the rest of the shift. It starts oscillation_blank_s into the phase.
    # oscillation_threshold_a = 0 disables it. With the hand-tuned gains before the search
    # (kappa2 250, no adaptation) a floor of 0.4 was too deep (sweep seed 1: 0.4 -> 99.1 %,
    # 0.55 -> 99.2 %); the second search settled at 0.506, the fifth (with the dead-time
    # prediction) at 0.483.
    oscillation_threshold_a: float = 0.0495
    oscillation_blank_s: float = 0.01
    oscillation_highpass_rad_s: float = 60.0
    oscillation_envelope_rad_s: float = 50.0
    # Detune only once the high-passed current has crossed the threshold with alternating
    # signs this many times: a ring. The step into the inertia phase (the torque phase's
    # current to the law's) crosses once, and with a slow, weak valve it alone set the guard
    # off. 0: the envelope alone decides; sf and ofb always run with 0.
    oscillation_reversals: int = 2
    detune_rate_per_s: float = 38.1
    detune_min: float = 0.483
    # sf and ofb (kappa1 100, no integral) keep their own floor: with ofb-int's 0.55 of
    # before they passed fewer sweep cases (seed 1: sf 41.4 -> 36.5 %, ofb 59.1 -> 52.6 %)
    detune_min_without_integral: float = 0.4
    # Input-gain adaptation (ofb-int only; false: the paper's law). The valve gain and the
    # clutch's mu, both unknown to the design model, scale the torque per ampere; the
    # observer's pressure is torque-equivalent, so its ratio to the nominal valve model
    # driven by the same current estimates that scale (least squares with a forgetting
    # time, a prior of theta = 1 worth gain_adaptation_prior_s of samples, clamped), and
    # the pressure law divides the current by it.
    gain_adaptation: bool = True
    gain_adaptation_time_s: float = 0.062
    gain_adaptation_blank_s: float = 0.02
    gain_adaptation_prior_s: float = 0.02
    gain_adaptation_min: float = 0.718
    gain_adaptation_max: float = 1.31


@dataclass(frozen=True)
class ReferenceCal:
    # The inertia phase ends at lock-up (slip below lockup_slip_rad_s), some 20-30 ms before
    # the cubic reaches zero: 0.42 s puts the measured phase at ~0.40 s.
    duration_s: float = 0.42
    # The cubic starts with the slip rate measured over this window (a difference quotient).
    start_rate_window_s: float = 0.01
    # ... measured on min(slip, w_t/(1+gamma)): the slip with brake A's backward turning (a
    # torque-phase flare) taken out. A flare's rebound ends the torque phase with the slip
    # falling at ~1000 rad/s^2 only because brake A is stopping the ring; a cubic started at
    # that rate asks for a slip rate the clutch cannot keep once the ring is stopped. With
    # the ring held or turning forward (a normal hand-over) this is the measured slip rate.
    start_rate_without_flare: bool = True


@dataclass(frozen=True)
class ShiftCal:
    # Shift map: upshift line (vehicle speed at which 1->2 is requested) vs throttle.
    upshift_throttle_pct: tuple[float, ...] = (0.0, 20.0, 50.0, 90.0, 100.0)
    upshift_speed_kmh: tuple[float, ...] = (15.0, 18.0, 28.0, 40.0, 42.0)
    hold_a_current_a: float = 1.0  # brake A fully applied in 1st gear
    fast_fill_current_a: float = 0.8
    fast_fill_s: float = 0.049
    fill_s: float = 0.15  # fast fill + hold at kiss point
    # above the nominal kiss point while filling: high enough that a weak valve or a
    # stiffer spring (sweep envelope: gain x0.85, spring x1.3) still strokes the piston
    fill_hold_margin_kpa: float = 130.0
    torque_phase_s: float = 0.12
    # Torque hand-over estimate: the engine's reported torque (PLANT_Powertrain.EngineTorque)
    # times the converter torque ratio, rather than the converter tables alone, which are
    # off by the converter/engine characteristic scatter (+-15 % in the heavy/light cases).
    handover_uses_engine_torque: bool = True
    # clutch B takes this much of the turbine torque by the end of the torque phase (its
    # model's; with mu x0.85 and gain x0.85 B has ~0.75 of that, the flare adder below helps)
    b_torque_overlap: float = 1.34
    a_release_margin: float = 1.3  # brake A capacity kept this much above its reaction torque
    # Closed-loop torque phase. Brake A slipping backwards (ring speed w_t - (1+gamma)*slip
    # below zero: the engine flares) means clutch B carries less than its model says
    # (weak valve, low mu, stiff spring, late fill): B's pressure gets an integral and a
    # proportional adder on the flare beyond the threshold, and A stops releasing.
    # 250 / 5: the sweep (N = 1000, seed 1) passes 99.1 % of ofb-int shifts, against
    # 98.5 % with no adder and 97.4 % with twice these gains. Stronger, the adder leaves B's
    # pressure far above what the inertia-phase law asks for at the hand-over, and its first
    # samples dump it (commands near 0 A): the slip flares back and the loop rings.
    flare_threshold_rad_s: float = 3.0
    flare_integral_kpa_per_rad: float = 250.0
    flare_proportional_kpa_s_per_rad: float = 5.0
    lockup_slip_rad_s: float = 2.0
    lockup_ramp_s: float = 0.10
    # No lock-up this long after the reference reached zero -> finish by the lock-up ramp
    # (a TCU bounds its shift time, here to 0.445 s; the summary reports the slip left).
    inertia_overrun_s: float = 0.025


@dataclass(frozen=True)
class TimingCal:
    sample_s: float = 0.001
    actuation_delay_samples: int = 1  # command computed at tick k acts from tick k+1 (bus)


@dataclass(frozen=True)
class Calibration:
    design_model: DesignModelCal = field(default_factory=DesignModelCal)
    clutch_b: ClutchCal = field(default_factory=lambda: ClutchCal(0.075, 8, 0.0095, 600.0))
    brake_a: ClutchCal = field(default_factory=lambda: ClutchCal(0.085, 8, 0.011, 700.0))
    valve: ValveCal = field(default_factory=ValveCal)
    torque_converter: TorqueConverterCal = field(default_factory=TorqueConverterCal)
    observer: ObserverCal = field(default_factory=ObserverCal)
    slip_controller: SlipControllerCal = field(default_factory=SlipControllerCal)
    reference: ReferenceCal = field(default_factory=ReferenceCal)
    shift: ShiftCal = field(default_factory=ShiftCal)
    timing: TimingCal = field(default_factory=TimingCal)
    source: str = "built-in defaults"

    def replace(self, **sections: dict[str, Any]) -> "Calibration":
        """Copy with some fields changed, e.g. ``cal.replace(observer={"l1": -100})``."""
        return _apply(self, sections, "replace()")


def load_calibration(path: str | Path | None = None) -> Calibration:
    path = Path(path) if path is not None else DEFAULT_CALIBRATION_PATH
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationError(f"calibration {path}: no such file") from None
    except OSError as exc:
        raise CalibrationError(f"calibration {path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise CalibrationError(f"calibration {path}: not UTF-8 text: {exc.reason} at byte {exc.start}") from None
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"calibration {path}: not valid TOML: {exc}") from None
    cal = _apply(Calibration(), data, str(path))
    return dataclasses.replace(cal, source=str(path))


def _apply(cal: Calibration, data: dict[str, Any], source: str) -> Calibration:
    sections = {f.name for f in dataclasses.fields(Calibration) if f.name != "source"}
    changes = {}
    for sec, values in data.items():
        if sec not in sections:
            raise CalibrationError(f"calibration {source}: unknown section [{_k(sec)}] (known: {', '.join(sorted(sections))})")
        if not isinstance(values, dict):
            raise CalibrationError(f"calibration {source}: [{sec}] must be a table, got {type(values).__name__}")
        current = getattr(cal, sec)
        changes[sec] = _replace_section(current, values, f"{source}", sec)
    cal = dataclasses.replace(cal, **changes)
    _check_cross(cal, source)
    return cal


def _replace_section(obj, values: dict[str, Any], source: str, sec: str):
    fields = {f.name: f for f in dataclasses.fields(obj)}
    kw = {}
    for key, val in values.items():
        if key not in fields:
            raise CalibrationError(
                f"calibration {source}: unknown key '{sec}.{_k(key)}' (known in [{sec}]: {', '.join(fields)})")
        kw[key] = _coerce(getattr(obj, key), val, f"{source}: '{sec}.{key}'")
    new = dataclasses.replace(obj, **kw)
    _validate(new, source, sec)
    return new


def _coerce(default, val, where):
    if isinstance(default, bool):
        if not isinstance(val, bool):
            raise CalibrationError(f"calibration {where} must be true/false, got {val!r}")
        return val
    if isinstance(default, int):
        if isinstance(val, bool) or not isinstance(val, int):
            raise CalibrationError(f"calibration {where} must be an integer, got {val!r}")
        return val
    if isinstance(default, float):
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise CalibrationError(f"calibration {where} must be a number, got {val!r}")
        return float(val)
    if isinstance(default, tuple):
        if not isinstance(val, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in val):
            raise CalibrationError(f"calibration {where} must be an array of numbers, got {val!r}")
        return tuple(float(v) for v in val)
    raise CalibrationError(f"calibration {where}: cannot be set from a file")


# Physical envelope of an accepted calibration (calibration files are fuzzed,
# tests/test_fuzz_files.py): explicit bounds below; any other number of non-zero default keeps
# the default's sign and lies within ENVELOPE_FACTOR of it (a factor of 20 admits the paper's
# own gains next to the tuned ones). Tables: values in TABLE_BOUNDS.
ENVELOPE_FACTOR = 20.0
BOUNDS = {"valve.current_min_a": (0.0, 10.0), "timing.actuation_delay_samples": (0, 20),
          "slip_controller.predict_valve_dead_time_samples": (0, 20), "slip_controller.oscillation_reversals": (0, 20),
          # the paper's kappa2 = 15 (paper_gains.toml) next to the tuned ones
          "slip_controller.kappa2_per_s": (1.0, 5000.0), "slip_controller.kappa2_without_integral_per_s": (1.0, 5000.0),
          "slip_controller.mu_min": (0.001, 1.0),
          # the guard and the flare adder: 0 switches them off
          "slip_controller.oscillation_threshold_a": (0.0, 1.0), "slip_controller.detune_min": (0.05, 1.0),
          "slip_controller.detune_min_without_integral": (0.05, 1.0),
          "slip_controller.gain_adaptation_min": (0.1, 1.0), "slip_controller.gain_adaptation_max": (1.0, 10.0),
          "shift.flare_integral_kpa_per_rad": (0.0, 1e4), "shift.flare_proportional_kpa_s_per_rad": (0.0, 1e3)}
TABLE_BOUNDS = {"mu_slip_rad_s": (0.0, 2000.0), "mu": (0.001, 1.0), "speed_ratio": (0.0, 1.0),
                "k_factor_rad_s_per_sqrt_nm": (1.0, 1e4), "torque_ratio_sr": (0.0, 2.0),
                "torque_ratio": (0.5, 5.0), "upshift_throttle_pct": (0.0, 100.0),
                "upshift_speed_kmh": (0.0, 300.0)}


def envelope(key: str) -> tuple[float, float] | None:
    """The accepted range of the numeric calibration key 'section.field' (None: any finite value)."""
    if key in BOUNDS:
        return BOUNDS[key]
    sec, name = key.split(".")
    d = getattr(getattr(Calibration(), sec), name)  # the built-in default
    if d is None or isinstance(d, bool) or not isinstance(d, (int, float)) or d == 0:
        return None
    lo, hi = sorted((d / ENVELOPE_FACTOR, d * ENVELOPE_FACTOR))
    if isinstance(d, int):
        lo, hi = max(1, math.ceil(lo)), math.floor(hi)
    return lo, hi


def _envelope(obj, source: str, sec: str) -> None:
    for f in dataclasses.fields(obj):
        v, key = getattr(obj, f.name), f"{sec}.{f.name}"
        if isinstance(v, bool):
            continue
        if isinstance(v, tuple):
            lo, hi = TABLE_BOUNDS.get(f.name, (-math.inf, math.inf))
            bad = [x for x in v if not lo <= x <= hi]
            if bad:
                raise CalibrationError(f"calibration {source}: '{key}' values must be in [{lo:g}, {hi:g}], got {bad[0]!r}")
            continue
        if not isinstance(v, (int, float)):
            continue
        rng = envelope(key)
        if rng is None:
            if not math.isfinite(v):
                raise CalibrationError(f"calibration {source}: '{key}' must be finite, got {v!r}")
            continue
        lo, hi = rng
        if not lo <= v <= hi:
            raise CalibrationError(f"calibration {source}: '{key}' must be in [{lo:g}, {hi:g}], got {v!r}")


def _check_cross(cal: Calibration, source: str) -> None:
    v, sh = cal.valve, cal.shift
    if not v.current_min_a < v.current_max_a:
        raise CalibrationError(f"calibration {source}: 'valve.current_min_a' must be below "
                               f"valve.current_max_a ({v.current_max_a}), got {v.current_min_a!r}")
    for name in ("hold_a_current_a", "fast_fill_current_a"):
        i = getattr(sh, name)
        if not v.current_min_a <= i <= v.current_max_a:
            raise CalibrationError(f"calibration {source}: 'shift.{name}' must be within the valve current "
                                   f"range [{v.current_min_a:g}, {v.current_max_a:g}], got {i!r}")


def _validate(obj, source: str, sec: str) -> None:
    # Tables: equal lengths and increasing breakpoints; checked by building them.
    if isinstance(obj, ClutchCal):
        pairs = [("mu_slip_rad_s", "mu")]
    elif isinstance(obj, TorqueConverterCal):
        pairs = [("speed_ratio", "k_factor_rad_s_per_sqrt_nm"), ("torque_ratio_sr", "torque_ratio")]
    elif isinstance(obj, ShiftCal):
        pairs = [("upshift_throttle_pct", "upshift_speed_kmh")]
    else:
        pairs = []
    for xn, yn in pairs:
        try:
            Table1D(getattr(obj, xn), getattr(obj, yn), f"{sec}.{yn}")
        except ValueError as exc:
            raise CalibrationError(f"calibration {source}: {exc}") from None
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        positive = f.name.endswith(("_s", "_kg_m2", "_m", "_m2", "_kg", "_per_s")) and "min" not in f.name
        if positive and isinstance(v, float) and not v > 0.0:
            raise CalibrationError(f"calibration {source}: '{sec}.{f.name}' must be > 0, got {v}")
    _envelope(obj, source, sec)

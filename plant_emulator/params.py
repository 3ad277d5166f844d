"""Plant parameters: frozen dataclasses, one per section, units in the field names.

Defaults are typical nominal parameters (docs/plant-model.md) (no plant/controller
mismatch: valve tau 20 ms, gain scale 1, no dead time, mu/spring scale 1).  The shipped
scenario files (``scenarios/*.toml``) switch the plant/controller mismatch on explicitly.

Tables are pairs of tuples (breakpoints, values); they are linearly interpolated and
clamped beyond their ends.  Breakpoints must be strictly increasing.

Each field carries a ``check`` in its metadata: ``pos`` (> 0), ``nonneg`` (>= 0),
``any`` (finite number), ``int_pos`` (integer >= 1), ``frac`` (0..1), ``table`` (tuple of
numbers), ``str``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any


def _f(default: float, check: str = "pos") -> Any:
    return field(default=float(default), metadata={"check": check})


def _t(default: tuple) -> Any:
    return field(default=tuple(float(v) for v in default), metadata={"check": "table"})


def _i(default: int) -> Any:
    return field(default=int(default), metadata={"check": "int_pos"})


@dataclass(frozen=True)
class EngineParams:
    """2.0 L gasoline engine.  Net crank torque
    T = fuel * phi(throttle, w) * (torque_scale*T_full(w) + T_fric(w)) - T_fric(w) + T_gov,
    phi = (1-exp(-x/xc))/(1-exp(-1/xc)), x = throttle/100, xc = part_load_shape*w/w_ref
    (a part-load map: small openings give most of the torque at low speed),
    T_fric = c0 + c1 w + c2 w^2 (friction + pumping, also the engine-brake torque at
    zero throttle), fuel = 1 below limiter_start_rpm falling linearly to 0 (fuel cut) at
    fuel_cut_rpm, T_gov a PI idle governor (only adds torque, clamped)."""
    inertia_kg_m2: float = _f(0.16)            # engine + impeller
    torque_scale: float = _f(1.0)
    full_load_speed_rpm: tuple = _t((1000, 1500, 2000, 2500, 3000, 3500, 4000, 4500,
                                     5000, 5500, 6000, 6500))
    full_load_torque_nm: tuple = _t((150, 163, 174, 182, 188, 193, 197, 198,
                                     196, 190, 180, 165))
    friction_c0_nm: float = _f(9.0, "nonneg")
    friction_c1_nm_s_per_rad: float = _f(0.012, "nonneg")
    friction_c2_nm_s2_per_rad2: float = _f(1.8e-5, "nonneg")
    part_load_shape: float = _f(0.25)
    part_load_ref_rpm: float = _f(3000.0)
    idle_speed_rpm: float = _f(800.0)
    idle_gov_kp_nm_s_per_rad: float = _f(2.0, "nonneg")
    idle_gov_ki_nm_per_rad: float = _f(25.0, "nonneg")
    idle_gov_max_torque_nm: float = _f(60.0, "nonneg")
    limiter_start_rpm: float = _f(6400.0)
    fuel_cut_rpm: float = _f(6600.0)


@dataclass(frozen=True)
class TorqueConverterParams:
    """Impeller torque = capacity_scale * (w_e / K(SR))^2, turbine torque = TR(SR) * impeller
    torque, SR = w_t / w_e.  K is tabulated up to its last breakpoint SR_c (< 1); between
    SR_c and 1 the capacity factor 1/K^2 falls linearly to 0 at SR = 1 (coupling, K -> inf).
    Overrun (SR > 1): the turbine drives the impeller, torque = -capacity_scale *
    overrun_capacity_ratio * cf(w_e/w_t) * w_t^2 with TR = 1 (C1-continuous through SR = 1
    for ratio 1).  No lock-up clutch."""
    capacity_scale: float = _f(1.0)
    k_factor_sr: tuple = _t((0.0, 0.2, 0.4, 0.6, 0.7, 0.8, 0.85, 0.9, 0.94))
    k_factor_rad_s_per_sqrt_nm: tuple = _t((16.5, 16.6, 16.9, 17.6, 18.4, 19.9, 21.3,
                                            24.3, 30.0))
    torque_ratio_sr: tuple = _t((0.0, 0.2, 0.4, 0.6, 0.8, 0.86))
    torque_ratio: tuple = _t((2.23, 1.95, 1.67, 1.39, 1.11, 1.0))
    overrun_capacity_ratio: float = _f(1.0)
    min_speed_rad_s: float = _f(1.0)           # guard for the speed-ratio division


@dataclass(frozen=True)
class DrivelineParams:
    """Two-speed planetary: sun = turbine, carrier = output, ring held by brake A (1st,
    i1 = 1 + 1/gamma), clutch B couples turbine and carrier (2nd, i2 = 1).
    J_in = turbine + sun_other; J_out = carrier."""
    gamma: float = _f(0.5)                     # sun teeth / ring teeth
    final_drive_ratio: float = _f(4.0)
    turbine_inertia_kg_m2: float = _f(0.06)
    sun_other_inertia_kg_m2: float = _f(0.005, "nonneg")
    ring_inertia_kg_m2: float = _f(0.015)
    carrier_inertia_kg_m2: float = _f(0.02)


@dataclass(frozen=True)
class FrictionElementParams:
    """Wet multi-plate element.  T = mu_scale*mu(|slip|)*R*N*max(A*p - F_s*spring_force_scale, 0)
    * sign(slip); static capacity uses mu_static.  Fill model (one state s): for s in [0, 1]
    the piston strokes, the chamber pressure sits on the return-spring line
    p = p_kiss*(preload + (1-preload)*s), p_kiss = F_s*scale/A; beyond the kiss point (s > 1)
    the plates are in contact and p = p_kiss + (s-1)*K_c rises with chamber stiffness.
    At s = 0 (empty, piston on its stop) the chamber pressure is the valve pressure up to
    the preload.  ds/dt = (p_valve - p(s)) / (1 MPa * fill_time_s_at_1mpa): fill takes ~fill_time at
    1 MPa over-pressure, pressure above the kiss point follows the valve with chamber_tau_s,
    and the element drains back to s = 0 (spring pushes the oil out) when released."""
    radius_m: float = _f(0.075)
    friction_surfaces: float = _f(8.0)
    piston_area_m2: float = _f(0.0095)
    spring_force_n: float = _f(600.0, "nonneg")
    spring_force_scale: float = _f(1.0, "nonneg")
    spring_preload_fraction: float = _f(0.6, "frac")
    mu_scale: float = _f(1.0)
    mu_slip_rad_s: tuple = _t((0.0, 50.0, 100.0, 200.0, 300.0, 400.0))
    mu: tuple = _t((0.110, 0.117, 0.123, 0.131, 0.136, 0.140))
    mu_static: float = _f(0.13)
    fill_time_s_at_1mpa: float = _f(0.06)
    chamber_tau_s: float = _f(0.003)


@dataclass(frozen=True)
class BrakeAParams(FrictionElementParams):
    radius_m: float = _f(0.085)
    piston_area_m2: float = _f(0.011)
    spring_force_n: float = _f(700.0, "nonneg")
    fill_time_s_at_1mpa: float = _f(0.08)


@dataclass(frozen=True)
class ClutchBParams(FrictionElementParams):
    pass


@dataclass(frozen=True)
class ValveParams:
    """Proportional pressure valve: p_cmd = min(gain_kpa_per_a*gain_scale*clip(i, 0, max),
    line_pressure), then a dead time (delay line at sub-step resolution) and a first-order
    lag tau_s."""
    gain_kpa_per_a: float = _f(1500.0)
    gain_scale: float = _f(1.0)
    tau_s: float = _f(0.020)
    dead_time_s: float = _f(0.0, "nonneg")
    max_current_a: float = _f(1.0)
    line_pressure_kpa: float = _f(1500.0)


@dataclass(frozen=True)
class ShaftParams:
    """Compliant drive shaft (both half shafts, wheel side of the final drive)."""
    stiffness_nm_per_rad: float = _f(9000.0)
    damping_nm_s_per_rad: float = _f(30.0, "nonneg")


@dataclass(frozen=True)
class TireParams:
    """Magic formula Fx = D*Fz*sin(C*atan(B k - E (B k - atan(B k)))), slip k from the
    first-order relaxation model  sigma dk/dt = (r w - v) - |v| k  (well-posed at standstill,
    k -> (r w - v)/|v| at speed), plus a low-speed damping force that fades out above
    low_speed_threshold_m_s.  Fz = normal_load_fraction * m g cos(grade)."""
    magic_b: float = _f(10.0)
    magic_c: float = _f(1.9)
    magic_d: float = _f(1.0)
    magic_e: float = _f(0.97, "any")
    relaxation_length_m: float = _f(0.3)
    low_speed_damping_n_s_per_m: float = _f(4000.0, "nonneg")
    low_speed_threshold_m_s: float = _f(1.5)
    normal_load_fraction: float = _f(1.0, "frac")


@dataclass(frozen=True)
class VehicleParams:
    mass_kg: float = _f(1500.0)
    wheel_radius_m: float = _f(0.30)
    wheel_inertia_kg_m2: float = _f(1.8)       # two driven wheels + tyres + discs
    # service brakes: wheel torque per bar of brake pressure (DRIVER_Demand.BrakePressure),
    # all of it on the one wheel of the model (the driven axle's, through its tyre): 60 Nm/bar
    # decelerates the 1500 kg car by about 1.3 m/s^2 per 10 bar
    service_brake_nm_per_bar: float = _f(60.0)


@dataclass(frozen=True)
class RoadParams:
    grade_deg: float = _f(0.0, "any")
    rolling_coeff: float = _f(0.012, "nonneg")
    cd_a_m2: float = _f(0.66, "nonneg")
    air_density_kg_m3: float = _f(1.2, "nonneg")
    gravity_m_s2: float = _f(9.81)
    rolling_reg_speed_m_s: float = _f(0.1)     # tanh regularisation of sign(v)


@dataclass(frozen=True)
class DriverParams:
    """Drive-away throttle: 0 until launch_delay_s, linear ramp to throttle_pct."""
    launch_delay_s: float = _f(0.2, "nonneg")
    throttle_pct: float = _f(90.0, "nonneg")
    throttle_ramp_s: float = _f(0.15, "nonneg")


@dataclass(frozen=True)
class DriverModelParams:
    """The driver model of a drive cycle (plant_emulator.driver_model): pedal and brake from
    the trace's feed-forward and a PI on the speed error, in percent of the engine's torque."""
    kp_pct_per_kmh: float = _f(10.0)
    ki_pct_per_kmh_s: float = _f(3.0, "nonneg")
    preview_s: float = _f(0.5)                 # the trace's acceleration read this far ahead
    ff_accel_pct_per_m_s2: float = _f(45.0, "nonneg")
    ff_speed_pct_per_kmh: float = _f(0.5, "nonneg")  # road load: the pedal that holds a speed
    coast_band_pct: float = _f(5.0, "nonneg")  # a negative demand this small is the engine's drag
    brake_bar_per_pct: float = _f(0.25)
    brake_max_bar: float = _f(80.0)
    hold_brake_bar: float = _f(15.0)           # at a standstill of the trace
    standstill_kmh: float = _f(0.5)
    pedal_rate_pct_per_s: float = _f(300.0)
    brake_rate_bar_per_s: float = _f(150.0)


@dataclass(frozen=True)
class IntegrationParams:
    substeps: int = _i(10)                     # fixed sub-steps per 1 ms


SECTIONS = ("engine", "torque_converter", "driveline", "brake_a", "clutch_b", "valve_a",
            "valve_b", "shaft", "tire", "vehicle", "road", "driver", "driver_model", "integration")

# (breakpoints field, values field) per section
TABLES = {
    "engine": (("full_load_speed_rpm", "full_load_torque_nm"),),
    "torque_converter": (("k_factor_sr", "k_factor_rad_s_per_sqrt_nm"),
                         ("torque_ratio_sr", "torque_ratio")),
    "brake_a": (("mu_slip_rad_s", "mu"),),
    "clutch_b": (("mu_slip_rad_s", "mu"),),
}


@dataclass(frozen=True)
class PlantParams:
    name: str = "default"
    engine: EngineParams = field(default_factory=EngineParams)
    torque_converter: TorqueConverterParams = field(default_factory=TorqueConverterParams)
    driveline: DrivelineParams = field(default_factory=DrivelineParams)
    brake_a: BrakeAParams = field(default_factory=BrakeAParams)
    clutch_b: ClutchBParams = field(default_factory=ClutchBParams)
    valve_a: ValveParams = field(default_factory=ValveParams)
    valve_b: ValveParams = field(default_factory=ValveParams)
    shaft: ShaftParams = field(default_factory=ShaftParams)
    tire: TireParams = field(default_factory=TireParams)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    road: RoadParams = field(default_factory=RoadParams)
    driver: DriverParams = field(default_factory=DriverParams)
    driver_model: DriverModelParams = field(default_factory=DriverModelParams)
    integration: IntegrationParams = field(default_factory=IntegrationParams)

    def get(self, dotted: str) -> Any:
        sec, key = dotted.split(".")
        return getattr(getattr(self, sec), key)


def section_fields(section_obj) -> dict:
    return {f.name: f for f in fields(section_obj)}


def check_value(check: str, value: Any) -> str | None:
    """Return None if ``value`` is acceptable for ``check``, else a description of what
    was expected."""
    def is_num(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    if check == "table":
        if not isinstance(value, (list, tuple)) or not all(is_num(v) for v in value):
            return "an array of numbers"
        if len(value) < 2:
            return "an array of at least 2 numbers"
        return None
    if check == "int_pos":
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            return "a positive integer"
        return None
    if check == "str":
        return None if isinstance(value, str) else "a string"
    if not is_num(value):
        return {"pos": "a positive number", "nonneg": "a non-negative number",
                "frac": "a number in [0, 1]"}.get(check, "a number")
    if check == "pos" and not value > 0:
        return "a positive number"
    if check == "nonneg" and not value >= 0:
        return "a non-negative number"
    if check == "frac" and not 0 <= value <= 1:
        return "a number in [0, 1]"
    return None


# Physical envelope (scenario files are fuzzed, tests/test_fuzz_files.py): a number that is
# not physical for this powertrain is rejected rather than left to overflow or go unstable in
# the integration. Explicit bounds below; any other number within ENVELOPE_FACTOR of its
# nominal default (pos fields down to default / ENVELOPE_FACTOR).
ENVELOPE_FACTOR = 10.0
BOUNDS: dict[str, tuple[float, float]] = {
    "road.grade_deg": (-30.0, 30.0),
    "valve_a.dead_time_s": (0.0, 0.05), "valve_b.dead_time_s": (0.0, 0.05),
    "integration.substeps": (1, 100),
    "driver.launch_delay_s": (0.0, 3600.0), "driver.throttle_pct": (0.0, 100.0),
    "driver.throttle_ramp_s": (0.0, 3600.0),
}
# table values (by field name): (min, max)
TABLE_BOUNDS: dict[str, tuple[float, float]] = {
    "full_load_speed_rpm": (0.0, 20000.0), "full_load_torque_nm": (0.0, 2000.0),
    "k_factor_sr": (0.0, 1.0), "k_factor_rad_s_per_sqrt_nm": (1.0, 1000.0),
    "torque_ratio_sr": (0.0, 2.0), "torque_ratio": (0.5, 5.0),
    "mu_slip_rad_s": (0.0, 2000.0), "mu": (0.0, 1.0),
}


def _envelope(sec: str, f, value) -> str | None:
    key = f"{sec}.{f.name}"
    if isinstance(value, tuple):
        lo, hi = TABLE_BOUNDS.get(f.name, (-math.inf, math.inf))
        bad = [v for v in value if not lo <= v <= hi]
        return f"must have values in [{lo:g}, {hi:g}], got {bad[0]!r}" if bad else None
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return None
    if key in BOUNDS:
        lo, hi = BOUNDS[key]
    else:
        d = abs(float(f.default))
        if d == 0.0:
            return None
        check = f.metadata.get("check", "any")
        lo = d / ENVELOPE_FACTOR if check == "pos" else (0.0 if check in ("nonneg", "frac") else -d * ENVELOPE_FACTOR)
        hi = d * ENVELOPE_FACTOR
    if not lo <= value <= hi:
        return f"must be in [{lo:g}, {hi:g}] (physical envelope), got {value!r}"
    return None


def validate(params: PlantParams) -> list[tuple[str, str]]:
    """Check every field and table of ``params``; return (dotted key, message) problems."""
    problems = []
    for sec in SECTIONS:
        obj = getattr(params, sec)
        for f in fields(obj):
            exp = check_value(f.metadata.get("check", "any"), getattr(obj, f.name))
            if exp is not None:
                problems.append((f"{sec}.{f.name}", f"must be {exp}, got {getattr(obj, f.name)!r}"))
            else:
                msg = _envelope(sec, f, getattr(obj, f.name))
                if msg is not None:
                    problems.append((f"{sec}.{f.name}", msg))
        for xk, yk in TABLES.get(sec, ()):
            xs, ys = getattr(obj, xk), getattr(obj, yk)
            if len(xs) != len(ys):
                problems.append((f"{sec}.{yk}", f"must have as many values as {sec}.{xk} "
                                 f"({len(xs)}), got {len(ys)}"))
            elif any(b <= a for a, b in zip(xs, xs[1:])):
                problems.append((f"{sec}.{xk}", f"breakpoints must be strictly increasing, "
                                 f"got {list(xs)!r}"))
    tc = params.torque_converter
    if tc.k_factor_sr and not tc.k_factor_sr[-1] < 1.0:
        problems.append(("torque_converter.k_factor_sr",
                         f"last breakpoint must be < 1 (coupling zone follows), got {tc.k_factor_sr[-1]!r}"))
    e = params.engine
    if not e.fuel_cut_rpm > e.limiter_start_rpm:
        problems.append(("engine.fuel_cut_rpm", f"must be above engine.limiter_start_rpm "
                         f"({e.limiter_start_rpm}), got {e.fuel_cut_rpm!r}"))
    return problems

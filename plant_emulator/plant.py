"""Plant (scalar, for the 1 ms real-time loop) and BatchPlant (numpy, N parameter variants)
-- thin wrappers around plant_emulator.physics, which holds the model (written once)."""
from __future__ import annotations

from dataclasses import dataclass, fields
from types import SimpleNamespace
from typing import Sequence

import numpy as np

from . import physics
from ._ops import ARRAY, SCALAR
from .params import PlantParams

NOMINAL_DT_S = 1e-3


@dataclass(frozen=True)
class ValveCommand:
    """What the TCU sends (TCU_ValveCmd)."""
    valve_a_current_a: float   # brake A valve (off-going in the 1->2 upshift)
    valve_b_current_a: float   # clutch B valve (on-coming)


@dataclass(frozen=True)
class EnergyLedger:
    """Cumulative energies (J) since t = 0, plus the current kinetic energy.
    Balance: engine_work_j = (kinetic_energy_j - kinetic_energy_j(t=0)) + losses
    + road_load_work_j + potential_energy_j."""
    engine_work_j: float
    tc_loss_j: float
    brake_a_loss_j: float
    clutch_b_loss_j: float
    shaft_damping_loss_j: float
    tire_slip_loss_j: float
    road_load_work_j: float
    potential_energy_j: float
    kinetic_energy_j: float

    def losses_j(self):
        return (self.tc_loss_j + self.brake_a_loss_j + self.clutch_b_loss_j
                + self.shaft_damping_loss_j + self.tire_slip_loss_j)


@dataclass(frozen=True)
class PlantOutputs:
    t_s: float
    throttle_pct: float
    engine_speed_rad_s: float
    engine_torque_nm: float
    turbine_speed_rad_s: float
    turbine_torque_nm: float
    output_speed_rad_s: float          # transmission output = carrier
    clutch_b_slip_rad_s: float         # turbine - output (DESIGN x2)
    ring_speed_rad_s: float
    pressure_a_kpa: float
    pressure_b_kpa: float
    brake_a_torque_nm: float
    clutch_b_torque_nm: float
    brake_a_locked: bool
    clutch_b_locked: bool
    output_torque_nm: float            # transmission output shaft torque (carrier)
    shaft_torque_nm: float             # drive shaft (wheel side of the final drive)
    wheel_speed_rad_s: float
    vehicle_speed_m_s: float
    vehicle_accel_m_s2: float
    clutch_b_power_w: float            # friction loss power in clutch B
    valves_deenergized: bool
    energy: EnergyLedger


@dataclass(frozen=True)
class BatchPlantOutputs:
    """Same field names as PlantOutputs, each an array of shape (N,); energy holds arrays."""
    t_s: np.ndarray
    throttle_pct: np.ndarray
    engine_speed_rad_s: np.ndarray
    engine_torque_nm: np.ndarray
    turbine_speed_rad_s: np.ndarray
    turbine_torque_nm: np.ndarray
    output_speed_rad_s: np.ndarray
    clutch_b_slip_rad_s: np.ndarray
    ring_speed_rad_s: np.ndarray
    pressure_a_kpa: np.ndarray
    pressure_b_kpa: np.ndarray
    brake_a_torque_nm: np.ndarray
    clutch_b_torque_nm: np.ndarray
    brake_a_locked: np.ndarray
    clutch_b_locked: np.ndarray
    output_torque_nm: np.ndarray
    shaft_torque_nm: np.ndarray
    wheel_speed_rad_s: np.ndarray
    vehicle_speed_m_s: np.ndarray
    vehicle_accel_m_s2: np.ndarray
    clutch_b_power_w: np.ndarray
    valves_deenergized: np.ndarray
    energy: EnergyLedger

    def row(self, i: int) -> PlantOutputs:
        """The i-th variant as a scalar PlantOutputs."""
        vals = {}
        for f in fields(PlantOutputs):
            v = getattr(self, f.name)
            if f.name == "energy":
                vals[f.name] = EnergyLedger(**{g.name: float(getattr(v, g.name)[i])
                                               for g in fields(EnergyLedger)})
            elif f.name in ("brake_a_locked", "clutch_b_locked", "valves_deenergized"):
                vals[f.name] = bool(v[i])
            else:
                vals[f.name] = float(v[i])
        return PlantOutputs(**vals)


def _collect(K, S, as_bool, as_float):
    ledger = EnergyLedger(
        engine_work_j=S.E_engine_work, tc_loss_j=S.E_tc_loss, brake_a_loss_j=S.E_a_loss,
        clutch_b_loss_j=S.E_b_loss, shaft_damping_loss_j=S.E_damp_loss,
        tire_slip_loss_j=S.E_tire_loss, road_load_work_j=S.E_road_work,
        potential_energy_j=S.E_pe, kinetic_energy_j=physics.kinetic_energy(K, S))
    tb = S.TB
    return dict(
        t_s=S.t, throttle_pct=S.thr, engine_speed_rad_s=S.we, engine_torque_nm=S.te,
        turbine_speed_rad_s=S.wt, turbine_torque_nm=S.tt, output_speed_rad_s=S.wc,
        clutch_b_slip_rad_s=S.slB, ring_speed_rad_s=S.wr,
        pressure_a_kpa=S.pA * 1e-3, pressure_b_kpa=S.pB * 1e-3,
        brake_a_torque_nm=S.TA, clutch_b_torque_nm=tb,
        brake_a_locked=as_bool(S.lockA), clutch_b_locked=as_bool(S.lockB),
        output_torque_nm=S.tload, shaft_torque_nm=S.ts, wheel_speed_rad_s=S.ww,
        vehicle_speed_m_s=S.v, vehicle_accel_m_s2=S.av,
        clutch_b_power_w=as_float(tb * S.slB), valves_deenergized=as_bool(S.lockA * 0.0),
        energy=ledger)


class Plant:
    """Scalar plant.  Initial state: vehicle at rest, engine at idle, 1st gear with brake A
    filled, at line pressure and locked (as if valve A were at full current), clutch B
    empty.  ``step(cmd, dt_s)`` holds cmd for dt_s and integrates with
    round(dt_s / (1 ms / substeps)) fixed sub-steps (at least one)."""

    def __init__(self, params: PlantParams):
        self.params = params
        self._h_nom = NOMINAL_DT_S / params.integration.substeps
        d = physics.derive(params, self._h_nom)
        self._K = physics.build_constants(SCALAR, [d])
        self._S = physics.initial_state(SCALAR, self._K, [d])

    @property
    def t_s(self) -> float:
        return self._S.t

    def _nsub(self, dt_s: float) -> tuple[int, float]:
        n = max(1, int(round(dt_s / self._h_nom)))
        return n, dt_s / n

    def step(self, cmd: ValveCommand, dt_s: float = NOMINAL_DT_S) -> PlantOutputs:
        K, S = self._K, self._S
        n, h = self._nsub(dt_s)
        if abs(h - self._h_nom) > 1e-12 * self._h_nom:
            _set_lag(K, self.params, h)
        pa, pb = physics.valve_commands(SCALAR, K, cmd.valve_a_current_a, cmd.valve_b_current_a)
        adv = physics.advance
        o = SCALAR
        t_end = S.t + dt_s     # one rounding per step: time does not depend on substeps
        for _ in range(n):
            adv(o, K, S, pa, pb, h)
        S.t = t_end
        if abs(h - self._h_nom) > 1e-12 * self._h_nom:
            _set_lag(K, self.params, self._h_nom)
        return self.outputs()

    def outputs(self) -> PlantOutputs:
        d = _collect(self._K, self._S, bool, float)
        # fast construction of the frozen dataclass (its generated __init__ costs ~10 us,
        # a twentieth of the 1 ms step budget); fields are exactly the dataclass fields
        o = object.__new__(PlantOutputs)
        o.__dict__.update(d)
        return o


def _set_lag(K, params_or_list, h):
    """Valve lag coefficients for a non-nominal sub-step (dead time stays in samples of the
    nominal sub-step)."""
    import math
    plist = params_or_list if isinstance(params_or_list, (list, tuple)) else [params_or_list]
    a = [1.0 - math.exp(-h / p.valve_a.tau_s) for p in plist]
    b = [1.0 - math.exp(-h / p.valve_b.tau_s) for p in plist]
    if isinstance(params_or_list, (list, tuple)):
        K.alphaA, K.alphaB = np.array(a), np.array(b)
    else:
        K.alphaA, K.alphaB = a[0], b[0]


class BatchPlant:
    """N plant variants stepped together (numpy arrays of shape (N,)); same physics as
    Plant.  All variants must share integration.substeps."""

    def __init__(self, params_list: Sequence[PlantParams]):
        self.params_list = list(params_list)
        if not self.params_list:
            raise ValueError("BatchPlant needs at least one PlantParams")
        subs = {p.integration.substeps for p in self.params_list}
        if len(subs) != 1:
            raise ValueError(f"BatchPlant: all variants need the same integration.substeps, got {sorted(subs)}")
        self._h_nom = NOMINAL_DT_S / subs.pop()
        ds = [physics.derive(p, self._h_nom) for p in self.params_list]
        self._K = physics.build_constants(ARRAY, ds)
        self._S = physics.initial_state(ARRAY, self._K, ds)
        self.n = len(ds)

    def select(self, keep) -> "BatchPlant":
        """The variants at indices ``keep``, in that order, state and all: a batch drops the
        variants it has finished with and steps on with the rest, bit for bit the same."""
        keep = np.asarray(keep, dtype=np.int64)
        new = BatchPlant.__new__(BatchPlant)
        new.params_list = [self.params_list[i] for i in keep]
        new._h_nom, new.n = self._h_nom, len(keep)
        new._K, new._S = SimpleNamespace(), SimpleNamespace()
        for src, dst in ((self._K, new._K), (self._S, new._S)):
            for name, v in vars(src).items():
                if hasattr(v, "select"):  # ArrayTable, ArrayDelay
                    v = v.select(keep)
                elif isinstance(v, np.ndarray) and v.shape == (self.n,):
                    v = v[keep]
                else:
                    raise TypeError(f"BatchPlant.select: {name} is {type(v).__name__}{getattr(v, 'shape', '')}, "
                                    f"expected an array of {self.n} variants")
                setattr(dst, name, v)
        return new

    def step(self, valve_a_current_a, valve_b_current_a, dt_s: float = NOMINAL_DT_S) -> BatchPlantOutputs:
        K, S = self._K, self._S
        n = max(1, int(round(dt_s / self._h_nom)))
        h = dt_s / n
        off_nominal = abs(h - self._h_nom) > 1e-12 * self._h_nom
        if off_nominal:
            _set_lag(K, self.params_list, h)
        ia = np.broadcast_to(np.asarray(valve_a_current_a, dtype=float), (self.n,))
        ib = np.broadcast_to(np.asarray(valve_b_current_a, dtype=float), (self.n,))
        pa, pb = physics.valve_commands(ARRAY, K, ia, ib)
        t_end = S.t + dt_s
        for _ in range(n):
            physics.advance(ARRAY, K, S, pa, pb, h)
        S.t = t_end
        if off_nominal:
            _set_lag(K, self.params_list, self._h_nom)
        return self.outputs()

    def outputs(self) -> BatchPlantOutputs:
        d = _collect(self._K, self._S, lambda x: np.asarray(x) != 0.0,
                     lambda x: np.asarray(x, dtype=float))
        d = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in d.items()}
        e = d["energy"]
        d["energy"] = EnergyLedger(**{g.name: np.array(getattr(e, g.name), dtype=float)
                                      for g in fields(EnergyLedger)})
        return BatchPlantOutputs(**d)

"""Plant (one vehicle, the 1 ms real-time loop) and BatchPlant (N parameter variants): thin
wrappers around the compiled model in plant_emulator.core (written once, N = 1 included)."""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Sequence

import numpy as np

from . import core
from .params import PlantParams

NOMINAL_DT_S = core.NOMINAL_DT_S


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
    service_brake_loss_j: float
    road_load_work_j: float
    potential_energy_j: float
    kinetic_energy_j: float

    def losses_j(self):
        return (self.tc_loss_j + self.brake_a_loss_j + self.clutch_b_loss_j
                + self.shaft_damping_loss_j + self.tire_slip_loss_j + self.service_brake_loss_j)


@dataclass(frozen=True)
class PlantOutputs:
    t_s: float
    throttle_pct: float
    engine_speed_rad_s: float
    engine_torque_nm: float
    turbine_speed_rad_s: float
    turbine_torque_nm: float
    output_speed_rad_s: float          # transmission output = carrier
    clutch_b_slip_rad_s: float         # turbine - output (the controlled slip)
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
    pedal_pct: float                   # the driver's accelerator pedal (DRIVER_Demand)
    brake_pressure_bar: float          # the driver's service brake pressure
    selector: float                    # the selector lever, as DRIVER_Demand.Selector's value (3 = D)
    energy: EnergyLedger


_BOOL = frozenset(("brake_a_locked", "clutch_b_locked", "valves_deenergized"))
assert tuple(f.name for f in fields(PlantOutputs))[:-1] == core.OUTPUT_FIELDS
assert tuple(f.name for f in fields(EnergyLedger)) == core.ENERGY_FIELDS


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
    pedal_pct: np.ndarray
    brake_pressure_bar: np.ndarray
    selector: np.ndarray
    energy: EnergyLedger

    def row(self, i: int) -> PlantOutputs:
        """The i-th variant as a scalar PlantOutputs."""
        vals = {}
        for f in fields(PlantOutputs):
            v = getattr(self, f.name)
            if f.name == "energy":
                vals[f.name] = EnergyLedger(**{g.name: float(getattr(v, g.name)[i]) for g in fields(EnergyLedger)})
            elif f.name in _BOOL:
                vals[f.name] = bool(v[i])
            else:
                vals[f.name] = float(v[i])
        return PlantOutputs(**vals)


class BatchPlant:
    """N plant variants (initial state: vehicle at rest, engine at idle, 1st gear with brake A
    filled, at line pressure and locked, clutch B empty). ``step(ia, ib, dt_s)`` holds the
    currents for dt_s and integrates each variant with round(dt_s / (1 ms / substeps))
    fixed sub-steps of its own (at least one)."""

    def __init__(self, params_list: Sequence[PlantParams], arrays: core.PlantArrays | None = None):
        self.params_list = list(params_list)
        if not self.params_list:
            raise ValueError("BatchPlant needs at least one PlantParams")
        self.arrays = arrays if arrays is not None else core.build(self.params_list)
        self.n = len(self.params_list)
        self._y = np.zeros((self.n, core.N_OUT))
        self._e = np.zeros((self.n, len(core.ENERGY_FIELDS)))

    def select(self, keep) -> "BatchPlant":
        """The variants at indices ``keep``, in that order, state and all."""
        keep = np.asarray(keep, dtype=np.int64)
        return BatchPlant([self.params_list[i] for i in keep], self.arrays.take(keep))

    def step(self, valve_a_current_a, valve_b_current_a, dt_s: float = NOMINAL_DT_S) -> BatchPlantOutputs:
        ia = np.ascontiguousarray(np.broadcast_to(np.asarray(valve_a_current_a, dtype=float), (self.n,)))
        ib = np.ascontiguousarray(np.broadcast_to(np.asarray(valve_b_current_a, dtype=float), (self.n,)))
        core.step_all(*self.arrays, ia, ib, float(dt_s))
        return self.outputs()

    def outputs(self) -> BatchPlantOutputs:
        a, y, e = self.arrays, self._y, self._e
        for i in range(self.n):
            core.outputs(a.k, a.s, i, y[i])
            core.energy(a.k, a.s, i, e[i])
        cols = {name: (y[:, j] != 0.0 if name in _BOOL else y[:, j].copy())
                for j, name in enumerate(core.OUTPUT_FIELDS)}
        ledger = EnergyLedger(**{name: e[:, j].copy() for j, name in enumerate(core.ENERGY_FIELDS)})
        return BatchPlantOutputs(**cols, energy=ledger)


class Plant:
    """One vehicle (see BatchPlant). ``step(cmd, dt_s) -> PlantOutputs``; the real-time plant
    uses ``step_raw`` and reads the output row ``y`` (core.OUTPUT_FIELDS order) instead."""

    def __init__(self, params: PlantParams, arrays: core.PlantArrays | None = None):
        self.params = params
        self.arrays = arrays if arrays is not None else core.build([params])  # (a state to go on from)
        self.y = np.zeros(core.N_OUT)
        self._e = np.zeros(len(core.ENERGY_FIELDS))
        core.outputs(self.arrays.k, self.arrays.s, 0, self.y)

    @property
    def t_s(self) -> float:
        return float(self.arrays.s["t"][0])

    def step_raw(self, ia: float, ib: float, dt_s: float = NOMINAL_DT_S) -> np.ndarray:
        """Advance dt_s with the currents held; return the output row (a view, updated in place)."""
        a = self.arrays
        core.step(a.k, a.s, a.tx, a.ty, a.tsl, a.tn, a.dbuf, a.dpos, a.dlen, 0, float(ia), float(ib), float(dt_s))
        core.outputs(a.k, a.s, 0, self.y)
        return self.y

    def step(self, cmd: ValveCommand, dt_s: float = NOMINAL_DT_S) -> PlantOutputs:
        self.step_raw(cmd.valve_a_current_a, cmd.valve_b_current_a, dt_s)
        return self.outputs()

    def set_inputs(self, pedal_pct: float, brake_bar: float = 0.0, selector: float = core.SELECTOR_D,
                   grade_deg: float = 0.0) -> None:
        """The driver's inputs and the road's grade from outside (a driver model, a drive
        cycle), held until set again; pedal < 0 returns to the scenario's throttle profile."""
        a = self.arrays
        core.set_inputs(a.k, a.s, a.tx, a.ty, a.tsl, a.tn, 0, float(pedal_pct), float(brake_bar), float(selector),
                        math.radians(grade_deg))
        core.outputs(a.k, a.s, 0, self.y)

    @property
    def state(self):
        """The state record (plant_emulator.core.STATE_DTYPE); call evaluate() after setting it."""
        return self.arrays.s[0]

    def evaluate(self) -> None:
        a = self.arrays
        core.evaluate_at(a.k, a.s, a.tx, a.ty, a.tsl, a.tn, 0)

    def outputs(self) -> PlantOutputs:
        a = self.arrays
        core.outputs(a.k, a.s, 0, self.y)
        core.energy(a.k, a.s, 0, self._e)
        vals = {name: (bool(v) if name in _BOOL else float(v)) for name, v in zip(core.OUTPUT_FIELDS, self.y)}
        return PlantOutputs(**vals, energy=EnergyLedger(*(float(v) for v in self._e)))

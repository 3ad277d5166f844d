"""The one closed-loop driver: plant and TCU logic stepped together, compiled, for N cases.

It imposes what the bus will: the TCU sees the plant every 1 ms, the 10 ms frame's signals
(output speed, throttle, engine torque) held between its updates, and its command acts one
sample late (``bus_delay_samples``: the plant applies the command of the previous tick, as
it does when the command frame arrives over the bus). `tcu-hil sim`, `sim --batch`, the
sweep and the tests all run it; N = 1 is one offline run.

Each case launches once in 1st gear; when its shift starts (the TCU leaves IDLE) the state
of plant, TCU and bus is copied to one row per controller, and each continues on its own
(before the inertia phase nothing in the TCU depends on the controller kind). A record
ends ``after_shift_s`` after its shift completed, or at ``max_duration_s``. Cases run in
parallel threads (numba prange); each case is independent of the others and of how many
threads there are.

Records hold one row per 1 ms sample: the columns of hil_scripts.results.record plus
``loop_gain_scale``. From ``record_pre_s`` before the shift (None: from t = 0); a record
that would overflow ``record_cap_s`` after the shift start is cut and flagged.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

import dbc
import dbc.messages
from dbc.messages import POWERTRAIN, SAMPLE_S, period_ticks
from dbc.numba_cache import drop_stale
from plant_emulator import PlantParams
from plant_emulator import core as pcore
from tcu import core as tcore
from tcu.calibration import Calibration
from tcu.phases import ControllerKind
from tcu.shift_schedule import ShiftSchedule

from hil_scripts.results.record import COLUMNS, RunRecord

# the cores (and the frame period) the driver compiles in: numba checks only this file
drop_stale(__file__, [*tcore.CACHE_SOURCES, tcore.__file__, *pcore.CACHE_SOURCES, pcore.__file__,
                      dbc.messages.__file__, str(dbc.DBC_PATH)])

POWERTRAIN_PERIOD_SAMPLES = period_ticks(POWERTRAIN)  # its signals are held between frames
RECORD_COLUMNS = COLUMNS + ("loop_gain_scale",)
_NC = len(RECORD_COLUMNS)
_NH = 6  # D's held signals before the commands in flight (see _run)
_Y, _O = pcore.Y, tcore.O


@dataclass(frozen=True)
class SimOptions:
    max_duration_s: float = 12.0
    after_shift_s: float = 0.6  # keep simulating after lock-up, for jerk and oscillation
    bus_delay_samples: int = 1
    record_pre_s: float | None = None  # None: record from t = 0
    record_cap_s: float = 3.0  # with record_pre_s: rows kept after the shift start
    # the shift a case is about: its TCU_Status.ShiftType value (0: the first shift, as the
    # scenario's drive-away gives it), and the driver's script that brings it (MANOEUVRE_FIELDS;
    # empty: the scenario's throttle profile)
    shift_type: int = 0
    manoeuvre: tuple = ()
    schedule: ShiftSchedule | None = None  # the TCU's shift schedule (None: the shipped one)


# The driver's script of a case (hil_scripts.envelope.shift_types): the pedal from the start;
# once the vehicle has been this fast (in this gear, 0: any, between shifts) for dwell_s, the
# pedal moves to its second value and the brake to its value, each at its rate.
MANOEUVRE_FIELDS = ("pedal_pct", "trigger_kmh", "trigger_gear", "dwell_s", "then_pedal_pct",
                    "pedal_rate_pct_per_s", "then_brake_bar", "brake_rate_bar_per_s")


@dataclass
class CaseResult:
    record: RunRecord
    shift_completed: bool  # the driver saw the shift end idle in another gear, within the run
    truncated: bool


# --- compiled kernel ---------------------------------------------------------------------
@njit(cache=True, inline="always")
def _row(rec, n, r, y, o, t):
    """Append one sample to record r: the plant sample the TCU used and what it made of it."""
    j = n[r]
    if j >= rec.shape[1]:
        return False
    w = rec[r, j]
    w[0] = t
    w[1] = y[_Y.throttle_pct]
    w[2] = y[_Y.engine_speed_rad_s]
    w[3] = y[_Y.engine_torque_nm]
    w[4] = y[_Y.turbine_speed_rad_s]
    w[5] = y[_Y.output_speed_rad_s]
    w[6] = y[_Y.clutch_b_slip_rad_s]
    w[7] = y[_Y.pressure_a_kpa]
    w[8] = y[_Y.pressure_b_kpa]
    w[9] = o[_O.valve_a_current_a]
    w[10] = o[_O.valve_b_current_a]
    w[11] = o[_O.shift_phase]
    w[12] = o[_O.current_gear]
    w[13] = o[_O.target_gear]
    w[14] = o[_O.slip_ref_rad_s]
    w[15] = o[_O.slip_error_rad_s]
    w[16] = o[_O.pressure_b_est_kpa]
    w[17] = o[_O.pressure_b_des_kpa]
    w[18] = o[_O.integral_state]
    w[19] = y[_Y.output_torque_nm]
    w[20] = y[_Y.vehicle_accel_m_s2]
    w[21] = y[_Y.vehicle_speed_m_s]
    w[22] = y[_Y.clutch_b_power_w]
    w[23] = o[_O.loop_gain_scale]
    n[r] = j + 1
    return True


@njit(cache=True, inline="always")
def _toward(x, target, step):
    return min(target, x + step) if target > x else max(target, x - step)


@njit(cache=True)
def _run(P, T, D, X, O, rec, n, L, done, cut, r, k0, n_max, after, ring, M, stage, G0, tgt):
    """Step record r from sample k0 to its end; returns -1 then. With ring > 0 this is the
    launch: it stops at the sample before which the shift started (of type tgt, 0: any;
    returns it), and keeps the last `ring` rows in a ring (L[r]: rows written so far).
    M: the driver's script (MANOEUVRE_FIELDS; empty: none), stage[r] its stage (>= 0: the
    samples its trigger has held; -1: triggered); the shift is
    done once idle again in another gear than G0[r], the one it started in.

    D[r]: [held output speed, throttle, engine torque, pedal, brake, selector (the 10 ms
    frames' signals), then the commands on the bus, (A, B) pairs oldest first]."""
    PK, PS, PTX, PTY, PTSL, PTN, PDB, PDP, PDL = P
    TC, TS, TTX, TTY, TTN, TUH, TSH = T
    y = np.empty(pcore.N_OUT)
    d = D[r]
    nd = (d.shape[0] - _NH) // 2
    xi, oi = X[r], O[r]
    k = k0
    while k <= n_max:
        if ring > 0 and TS[r].phase != tcore.IDLE and (tgt == 0 or TS[r].shift_type == tgt):
            return k
        pcore.outputs(PK, PS, r, y)
        if k % POWERTRAIN_PERIOD_SAMPLES == 0:  # the 10 ms frames' signals, held
            d[0] = y[_Y.output_speed_rad_s]
            d[1] = y[_Y.throttle_pct]
            d[2] = y[_Y.engine_torque_nm]
            d[3] = y[_Y.pedal_pct]
            d[4] = y[_Y.brake_pressure_bar]
            d[5] = y[_Y.selector]
        t = k * SAMPLE_S
        xi[0] = t
        xi[1] = y[_Y.turbine_speed_rad_s]
        xi[2] = y[_Y.clutch_b_slip_rad_s]
        xi[3] = y[_Y.engine_speed_rad_s]
        xi[4] = d[0]
        xi[5] = d[1]
        xi[6] = d[2]
        xi[7] = y[_Y.pressure_b_kpa]
        xi[8] = 1.0
        xi[10] = d[3]
        xi[11] = d[4]
        xi[12] = d[5]
        xi[13] = 1.0
        tcore.step(TC, TS, TTX, TTY, TTN, TUH, TSH, X, O, r)
        if ring > 0:
            n[r] = L[r] % ring
            L[r] += 1
        if not _row(rec, n, r, y, oi, t):
            cut[r] = True
        if done[r] < 0 and ring == 0 and oi[_O.current_gear] != G0[r] and oi[_O.shift_phase] == tcore.IDLE:
            done[r] = k
        if done[r] >= 0 and k - done[r] >= after:
            return -1
        # the command goes on the bus; the plant applies the one sent bus_delay samples ago
        if nd > 0:
            ia, ib = d[_NH], d[_NH + 1]
            for q in range(nd - 1):
                d[_NH + 2 * q] = d[_NH + 2 + 2 * q]
                d[_NH + 1 + 2 * q] = d[_NH + 3 + 2 * q]
            d[_NH - 2 + 2 * nd] = oi[_O.valve_a_current_a]
            d[_NH - 1 + 2 * nd] = oi[_O.valve_b_current_a]
        else:
            ia, ib = oi[_O.valve_a_current_a], oi[_O.valve_b_current_a]
        if M.shape[0] > 0:  # the driver's script, ahead of the plant's step
            ps = PS[r]
            if stage[r] >= 0:  # counting the samples the trigger's condition has held
                ps.pedal = M[0]
                if (y[_Y.vehicle_speed_m_s] * 3.6 >= M[1] and (M[2] == 0.0 or TS[r].gear == M[2])
                        and TS[r].phase == tcore.IDLE):
                    stage[r] += 1
                    if stage[r] * SAMPLE_S >= M[3] - 1e-9:
                        stage[r] = -1
                else:
                    stage[r] = 0
            else:
                ps.pedal = _toward(ps.pedal, M[4], M[5] * SAMPLE_S)
                ps.brake_bar = _toward(ps.brake_bar, M[6], M[7] * SAMPLE_S)
            pcore.evaluate_at(PK, PS, PTX, PTY, PTSL, PTN, r)
        pcore.step(PK, PS, PTX, PTY, PTSL, PTN, PDB, PDP, PDL, r, ia, ib, SAMPLE_S)
        k += 1
    return -1


@njit(cache=True)
def _case(P, T, D, X, O, rec, n, L, done, cut, c, nk, n_max, after, ring, M, stage, G0, tgt):
    """Case c (rows c*nk .. c*nk+nk-1): launch on its first row, then one row per kind."""
    PK, PS, PTX, PTY, PTSL, PTN, PDB, PDP, PDL = P
    TC, TS, TTX, TTY, TTN, TUH, TSH = T
    r0 = c * nk
    k = _run(P, T, D, X, O, rec, n, L, done, cut, r0, 0, n_max, after, ring, M, stage, G0, tgt)
    G0[r0] = TS[r0].gear
    m = L[r0] if L[r0] < ring else ring
    if L[r0] > ring:  # the ring wrapped: oldest row first
        q = L[r0] % ring
        tmp = rec[r0, :ring].copy()
        rec[r0, :ring - q] = tmp[q:]
        rec[r0, ring - q:ring] = tmp[:q]
    n[r0] = m
    for j in range(1, nk):  # the same state for every controller; its own constants stay
        r = r0 + j
        PS[r] = PS[r0]
        PDB[r] = PDB[r0]
        PDP[r] = PDP[r0]
        TS[r] = TS[r0]
        TUH[r] = TUH[r0]
        TSH[r] = TSH[r0]
        D[r] = D[r0]
        rec[r, :m] = rec[r0, :m]
        n[r] = m
        done[r] = done[r0]
        cut[r] = cut[r0]
        stage[r] = stage[r0]
        G0[r] = G0[r0]
    if k >= 0:
        for j in range(nk):
            _run(P, T, D, X, O, rec, n, L, done, cut, r0 + j, k, n_max, after, 0, M, stage, G0, tgt)


@njit(cache=True, parallel=True)
def _cases(P, T, D, X, O, rec, n, L, done, cut, nk, n_max, after, ring, M, stage, G0, tgt):
    for c in prange(P[0].shape[0] // nk):
        _case(P, T, D, X, O, rec, n, L, done, cut, c, nk, n_max, after, ring, M, stage, G0, tgt)


# --- Python side -------------------------------------------------------------------------
def _repeat(arrays, nk):
    return type(arrays)(*(np.repeat(a, nk, axis=0) for a in arrays))


def run_cases(params_list: list[PlantParams], cal: Calibration | list[Calibration], controllers,
              options: SimOptions = SimOptions(), dtype=np.float64) -> list[list[CaseResult]]:
    """Every case under every controller: results[case][controller]."""
    kinds = [ControllerKind.parse(k) if isinstance(k, str) else k for k in controllers]
    n, nk = len(params_list), len(kinds)
    if not n or not nk:
        raise ValueError(f"closed loop: needs cases and controllers, got {n} and {nk}")
    cals = list(cal) if isinstance(cal, (list, tuple)) else [cal] * n
    if len(cals) != n:
        raise ValueError(f"closed loop: {n} cases but {len(cals)} calibrations")
    plant = _repeat(pcore.build(params_list), nk)
    if isinstance(cal, Calibration):
        tcu = tcore.build([cal] * nk, kinds, None if options.schedule is None else [options.schedule] * nk)
        tcu = type(tcu)(*(np.tile(a, (n,) + (1,) * (a.ndim - 1)) for a in tcu))
    else:
        tcu = tcore.build([c for c in cals for _ in kinds], kinds * n,
                          None if options.schedule is None else [options.schedule] * (n * nk))
    nd = options.bus_delay_samples
    D = np.zeros((n * nk, _NH + 2 * nd))
    D[:, _NH::2] = np.repeat([c.shift.hold_a_current_a for c in cals], nk)[:, None]
    n_max = int(round(options.max_duration_s / SAMPLE_S))
    if options.record_pre_s is None:
        ring = cap = n_max + 1
    else:
        ring = max(1, int(round(options.record_pre_s / SAMPLE_S)))
        cap = ring + int(round(options.record_cap_s / SAMPLE_S))
    rows = n * nk
    # Recorded in float64 always, and rounded to ``dtype`` when read out below: the same
    # values as a float32 record (numba's store rounds as astype does), but one compiled
    # specialization of the driver instead of two (each ~35 s to compile on a fresh clone).
    rec = np.zeros((rows, cap, _NC))
    cnt, launched = np.zeros(rows, np.int64), np.zeros(rows, np.int64)
    done, cut = np.full(rows, -1, np.int64), np.zeros(rows, np.bool_)
    X = np.zeros((rows, len(tcore.INPUT_FIELDS)))
    O = np.zeros((rows, len(tcore.OUTPUT_FIELDS)))
    if options.manoeuvre and len(options.manoeuvre) != len(MANOEUVRE_FIELDS):
        raise ValueError(f"closed loop: a manoeuvre has {len(MANOEUVRE_FIELDS)} values {MANOEUVRE_FIELDS}, "
                         f"got {len(options.manoeuvre)}")
    M = np.array(options.manoeuvre, dtype=np.float64)
    stage, G0 = np.zeros(rows, np.int64), np.ones(rows, np.int64)
    _cases(tuple(plant), tuple(tcu), D, X, O, rec, cnt, launched, done, cut, nk, n_max,
           options.after_shift_s / SAMPLE_S, ring, M, stage, G0, int(options.shift_type))
    out = []
    for c in range(n):
        row = []
        for j, kind in enumerate(kinds):
            r = c * nk + j
            data = rec[r, :cnt[r]]
            data = data.astype(dtype).astype(np.float64) if dtype != np.float64 else data.copy()
            cols = {name: data[:, q] for q, name in enumerate(RECORD_COLUMNS)}
            meta = {"scenario": params_list[c].name, "controller": kind.label, "mode": "offline",
                    "calibration": cals[c].source}
            row.append(CaseResult(RunRecord(cols, meta), bool(done[r] >= 0), bool(cut[r])))
        out.append(row)
    return out


def simulate(params: PlantParams, cal: Calibration, controller: ControllerKind | str,
             options: SimOptions = SimOptions()) -> RunRecord:
    """One offline run, recorded from t = 0 (meta: scenario, controller, shift_completed)."""
    res = run_cases([params], cal, [controller], options)[0][0]
    res.record.meta["shift_completed"] = res.shift_completed
    return res.record


def warm_up() -> None:
    """Compile (or load from the cache) the driver and the cores it calls."""
    from plant_emulator.params import PlantParams
    run_cases([PlantParams()], Calibration(), ["ofb-int"], SimOptions(max_duration_s=0.002))
    run_cases([PlantParams()], Calibration(), ["ofb-int"],
              SimOptions(max_duration_s=0.002, record_pre_s=0.001, record_cap_s=0.001))

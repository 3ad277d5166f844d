"""The plant's physics as compiled functions over state arrays (numba), for N variants.

Every variant is one row of a few arrays (``PlantArrays``): its constants ``k`` (a record
derived from PlantParams), its state ``s`` (a record), its lookup tables and the two valve
delay lines (their layout and ``derive``: plant_emulator.core_layout). ``step(arrays, i, ia, ib, dt)`` advances variant i by dt; the scalar real-time
plant is N = 1, a batch or a sweep loops over i. The formulas are plain scalar code, one
variant at a time, with the branches the model has (stick or slip, fill or pressure).

Degrees of freedom: engine+impeller w_e; planetary q = (w_t, w_c) (turbine/sun, carrier =
output; ring w_r = (1+g) w_c - g w_t); wheel w_w; vehicle v; shaft twist th; tyre slip
state kap; road distance x. Actuators: per valve a delay line + first-order lag state p_v,
per element a fill state s (see FrictionElementParams). Idle governor integral.

Integration: fixed sub-step h. ``evaluate`` computes every algebraic quantity at the
current state (torques, pressures, lock decisions), ``advance`` takes one explicit
(symplectic-ordered) Euler step with those torques and re-evaluates. Stick-slip:

* locked elements are constraints (brake A: w_r = 0, clutch B: w_t - w_c = 0); the
  constraint torques are solved exactly for the current lock set from
  M qdd = Q - a_A T_A - a_B T_B, a_A = (-g, 1+g), a_B = (1, -1) (both locked: 2x2 solve,
  gearbox held). If a required torque exceeds the static capacity the element unlocks
  (both locked: the one with the larger torque/capacity ratio first) and slips in the
  direction of that torque with the kinetic capacity.
* a slipping element whose slip crosses zero within a sub-step locks if its static
  capacity carries the constraint torque of the new lock set; the velocities are
  projected onto the constraint (momentum-consistent, M-orthogonal), the kinetic energy
  removed is booked as that element's friction loss.

Energy: each torque's work uses the sub-step mean speed (w0 + w1)/2; for explicit Euler
with torques held over the sub-step this makes sum(work) equal the change of kinetic
energy exactly (M symmetric). The only residual is the shaft spring's O(h^2) term.

The arithmetic is written operation for operation as the pure-Python model it replaced
(commit ddae076), so the two agree bit for bit (tests/test_parity.py).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from numba import njit

from dbc.numba_cache import drop_stale

from . import core_layout
from .params import PlantParams

# the data layout (plant_emulator.core_layout), re-exported: callers read it from here
from .core_layout import (CONST_DTYPE, ENERGY_FIELDS, N_OUT, NOMINAL_DT_S, OUTPUT_FIELDS, SELECTOR_D,  # noqa: F401
                          STATE_DTYPE, T_FULL, T_K, T_MUA, T_MUB, T_TR, Y, _TABLES, PlantArrays, derive)

# the modules the compiled functions take constants from (numba checks only this file
# against its cache)
CACHE_SOURCES = [core_layout.__file__]
drop_stale(__file__, CACHE_SOURCES)


def build(params_list: Sequence[PlantParams]) -> PlantArrays:
    """Arrays for the variants, each in its initial state (see ``init``)."""
    params_list = list(params_list)
    if not params_list:
        raise ValueError("plant: needs at least one PlantParams")
    ds = [derive(p, NOMINAL_DT_S / p.integration.substeps) for p in params_list]
    n = len(ds)
    names = CONST_DTYPE.names
    k = np.array([tuple(d[name] for name in names) for d in ds], CONST_DTYPE)  # one pass, not per field
    L = max(len(d[t][0]) for d in ds for t in _TABLES)
    tx, ty, tsl = np.zeros((n, 5, L)), np.zeros((n, 5, L)), np.zeros((n, 5, L))
    tn = np.zeros((n, 5), np.int64)
    for i, d in enumerate(ds):
        for j, name in enumerate(_TABLES):
            xp = tuple(float(v) for v in d[name][0])
            fp = tuple(float(v) for v in d[name][1])
            m = len(xp)
            tx[i, j, :m], ty[i, j, :m], tn[i, j] = xp, fp, m
            tsl[i, j, :m - 1] = [(fp[q + 1] - fp[q]) / (xp[q + 1] - xp[q]) for q in range(m - 1)]
    D = max(max(d["delayA"], d["delayB"]) for d in ds) + 1
    dlen = np.array([[d["delayA"], d["delayB"]] for d in ds], np.int64)
    arrays = PlantArrays(k, np.zeros(n, STATE_DTYPE), tx, ty, tsl, tn, np.zeros((n, 2, D)),
                         np.zeros((n, 2), np.int64), dlen)
    for i in range(n):
        init(arrays.k, arrays.s, arrays.tx, arrays.ty, arrays.tsl, arrays.tn, arrays.dbuf, arrays.dpos, i)
    return arrays


# --- compiled model ----------------------------------------------------------------------
@njit(cache=True, inline="always")
def _interp(x, tx, ty, tsl, tn, j):
    """Linear table j at x, clamped beyond its ends (bisect_right segment search)."""
    n = tn[j]
    lo, hi = 0, n
    while lo < hi:
        mid = (lo + hi) // 2
        if x < tx[j, mid]:
            hi = mid
        else:
            lo = mid + 1
    if lo <= 0:
        return ty[j, 0]
    if lo >= n:
        return ty[j, n - 1]
    q = lo - 1
    return ty[j, q] + tsl[j, q] * (x - tx[j, q])


@njit(cache=True, inline="always")
def _max(a, b):
    return a if a > b else b


@njit(cache=True, inline="always")
def _min(a, b):
    return a if a < b else b


@njit(cache=True, inline="always")
def _clip(x, lo, hi):
    return lo if x < lo else (hi if x > hi else x)


@njit(cache=True, inline="always")
def _sign(x):
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


@njit(cache=True)
def init(K, S, TX, TY, TSL, TN, DBUF, DPOS, i):
    """Vehicle at rest, engine at idle (governor at its equilibrium torque), 1st gear:
    brake A filled, at line pressure and locked, clutch B empty (s = 0) and open."""
    k, s = K[i], S[i]
    tx, ty, tsl, tn = TX[i], TY[i], TSL[i], TN[i]
    s.t = 0.0
    s.we = k.w_idle + 0.0
    s.wt = 0.0
    s.wc = 0.0
    s.ww = 0.0
    s.v = 0.0
    s.th = 0.0
    s.kap = 0.0
    s.x = 0.0
    # valve A at line-limited full current, chamber in equilibrium beyond the kiss point
    pA0 = _min(k.gainA * k.imaxA, k.plineA)
    s.pvA = pA0 + 0.0
    s.sA = 1.0 + (pA0 - k.pkA) / k.KcA
    s.pvB = 0.0
    s.sB = 0.0
    DBUF[i, 0, :] = pA0
    DBUF[i, 1, :] = 0.0
    DPOS[i, 0] = 0
    DPOS[i, 1] = 0
    s.lockA = 1.0
    s.lockB = 0.0
    s.dirA = 0.0
    s.dirB = 0.0
    # governor integral at equilibrium: engine friction + stall impeller torque at idle
    we = k.w_idle
    tfric = k.f0 + k.f1 * we + k.f2 * we * we
    kf = _interp(0.0, tx, ty, tsl, tn, T_K)
    s.gov = _clip(tfric + k.cap * we * we / (kf * kf), 0.0, k.gmax)
    s.E_engine_work = 0.0
    s.E_tc_loss = 0.0
    s.E_a_loss = 0.0
    s.E_b_loss = 0.0
    s.E_damp_loss = 0.0
    s.E_tire_loss = 0.0
    s.E_road_work = 0.0
    s.E_pe = 0.0
    s.E_brk_loss = 0.0
    # no input from outside yet: the scenario's throttle, no brake, D, the scenario's grade
    s.pedal = -1.0
    s.brake_bar = 0.0
    s.selector = SELECTOR_D
    s.fgrade_v = k.fgrade
    s.froll_v = k.froll0
    s.dfz_v = k.DFz
    evaluate(k, s, tx, ty, tsl, tn)


@njit(cache=True)
def evaluate(k, s, tx, ty, tsl, tn):
    """Algebraic part at the current state. May unlock elements (updates lock/dir)."""
    t = s.t
    # driver throttle: the pedal set from outside, else the scenario's drive-away profile
    thr = s.pedal if s.pedal >= 0.0 else k.thr_pct * _clip((t - k.t_launch) * k.inv_ramp, 0.0, 1.0)
    s.thr = thr
    s.tbrk = k.brk_nm_per_bar * s.brake_bar
    # engine
    we = s.we
    tfull = _interp(we, tx, ty, tsl, tn, T_FULL)
    tfric = k.f0 + k.f1 * we + k.f2 * we * we
    xc = k.xc_per_w * _max(we, 0.5 * k.w_idle)
    phi = (1.0 - math.exp(-0.01 * thr / xc)) / (1.0 - math.exp(-1.0 / xc))
    fuel = _clip((k.w_cut - we) * k.inv_lim_band, 0.0, 1.0)
    err = k.w_idle - we
    s.gov_err = err
    tgov = _clip(s.gov + k.kp * err, 0.0, k.gmax)
    te = fuel * (phi * (tfull + tfric) + tgov) - tfric
    s.te = te
    # torque converter
    wt = s.wt
    wed = _max(we, k.w_min)
    sr = wt / wed
    srd = _min(sr, 1.0)
    if srd <= k.sr_c:
        kf = _interp(srd, tx, ty, tsl, tn, T_K)
        cf = 1.0 / (kf * kf)
    else:
        cf = k.cf_slope * (1.0 - srd)
    over = sr > 1.0
    if over:
        srr = _min(we / _max(wt, k.w_min), 1.0)
        if srr <= k.sr_c:
            kfr = _interp(srr, tx, ty, tsl, tn, T_K)
            cfr = 1.0 / (kfr * kfr)
        else:
            cfr = k.cf_slope * (1.0 - srr)
        timp = k.cap * (-k.kover * cfr * wt * wt)
        tt = timp
    else:
        timp = k.cap * (cf * we * we)
        tt = _interp(srd, tx, ty, tsl, tn, T_TR) * timp
    s.sr = sr
    s.timp = timp
    s.tt = tt
    # shaft
    wc = s.wc
    ww = s.ww
    dws = wc * k.inv_fd - ww
    ts = k.ks * s.th + k.cs * dws
    s.dws = dws
    s.ts = ts
    tload = ts * k.inv_fd
    s.tload = tload
    # friction elements: chamber pressure from fill state; an empty chamber (piston on its
    # stop, s = 0) passes the valve pressure up to the preload
    sA = s.sA
    sB = s.sB
    if sA <= 1.0:
        pA = _min(s.pvA, k.ppreA) if sA <= 0.0 else k.ppreA + k.dpkA * sA
    else:
        pA = k.pkA + (sA - 1.0) * k.KcA
    if sB <= 1.0:
        pB = _min(s.pvB, k.ppreB) if sB <= 0.0 else k.ppreB + k.dpkB * sB
    else:
        pB = k.pkB + (sB - 1.0) * k.KcB
    s.pA = pA
    s.pB = pB
    capA = k.rnA * _max(k.areaA * pA - k.fsA, 0.0)
    capB = k.rnB * _max(k.areaB * pB - k.fsB, 0.0)
    lA = s.lockA
    lB = s.lockB
    wr = 0.0 if lA != 0.0 else k.g1 * wc - k.g * wt     # exactly 0 while locked
    slB = 0.0 if lB != 0.0 else wt - wc
    s.wr = wr
    s.slB = slB
    capAk = _interp(abs(wr), tx, ty, tsl, tn, T_MUA) * capA
    capBk = _interp(abs(slB), tx, ty, tsl, tn, T_MUB) * capB
    capAs = k.musA * capA
    capBs = k.musB * capB
    s.capAs = capAs
    s.capBs = capBs
    # generalized forces without element torques, free accelerations
    z1 = k.i11 * tt - k.i12 * tload
    z2 = k.i12 * tt - k.i22 * tload
    zA = k.g1 * z2 - k.g * z1
    zB = z1 - z2
    # both locked: 2x2 constraint torques
    TA2 = (k.Gbb * zA - k.Gab * zB) * k.idet
    TB2 = (k.Gaa * zB - k.Gab * zA) * k.idet
    s.TA2 = TA2
    s.TB2 = TB2
    aTA2 = abs(TA2)
    aTB2 = abs(TB2)
    dirA = s.dirA
    dirB = s.dirB
    if lA != 0.0 and lB != 0.0 and (aTA2 > capAs or aTB2 > capBs):
        if aTA2 * capBs >= aTB2 * capAs:
            dirA = _sign(TA2)
            lA = 0.0
        else:
            dirB = _sign(TB2)
            lB = 0.0
    # slip direction: sign of the slip, or the stored direction if it was locked/zero
    FA = capAk * (_sign(wr) if wr != 0.0 else dirA)
    FB = capBk * (_sign(slB) if slB != 0.0 else dirB)
    # A locked, B slipping
    TA1 = (zA - k.Gab * FB) / k.Gaa
    if lA != 0.0 and lB == 0.0 and abs(TA1) > capAs:
        dirA = _sign(TA1)
        lA = 0.0
        FA = capAk * dirA
    # B locked, A slipping
    TB1 = (zB - k.Gab * FA) / k.Gbb
    if lB != 0.0 and lA == 0.0 and abs(TB1) > capBs:
        dirB = _sign(TB1)
        lB = 0.0
        FB = capBk * dirB
    s.TA1 = TA1
    s.TB1 = TB1
    if lA != 0.0:
        TA = TA2 if lB != 0.0 else TA1
    else:
        TA = FA
    if lB != 0.0:
        TB = TB2 if lA != 0.0 else TB1
    else:
        TB = FB
    s.lockA = lA
    s.lockB = lB
    s.dirA = dirA
    s.dirB = dirB
    s.TA = TA
    s.TB = TB
    s.qd1 = z1 - k.uA1 * TA - k.uB1 * TB
    s.qd2 = z2 - k.uA2 * TA - k.uB2 * TB
    s.ae = (te - timp) / k.Je
    # tyre and road
    v = s.v
    Bk = k.B * s.kap
    fx = s.dfz_v * math.sin(k.C * math.atan(Bk - k.E * (Bk - math.atan(Bk))))
    vs = k.r * ww - v
    fx = fx + k.clow * _max(1.0 - abs(v) * k.inv_vlow, 0.0) * vs
    x = v * k.inv_vreg
    # tanh rounds to exactly +-1 beyond |x| = 22 (glibc returns 1 there without computing)
    th = 1.0 if x >= 22.0 else (-1.0 if x <= -22.0 else math.tanh(x))
    froad = s.froll_v * th + k.hrcda * v * abs(v)
    s.fx = fx
    s.vs = vs
    s.froad = froad
    s.aw = (ts - fx * k.r) / k.Jw
    s.av = (fx - froad - s.fgrade_v) * k.inv_m


@njit(cache=True, inline="always")
def _push(dbuf, dpos, dlen, j, x):
    """Delay line j: store x, return the value stored dlen[j] pushes ago (x itself if 0)."""
    d = dlen[j]
    if d == 0:
        return x
    q = dpos[j]
    out = dbuf[j, q]
    dbuf[j, q] = x
    dpos[j] = q + 1 if q + 1 < d else 0
    return out


@njit(cache=True, inline="always")
def advance(k, s, tx, ty, tsl, tn, dbuf, dpos, dlen, pcA, pcB, h, alphaA, alphaB):
    """One explicit sub-step of length h with the torques from the last evaluate()."""
    hh = 0.5 * h
    # valves: dead time then first-order lag; chambers: fill state
    pvA = s.pvA + (_push(dbuf, dpos, dlen, 0, pcA) - s.pvA) * alphaA
    pvB = s.pvB + (_push(dbuf, dpos, dlen, 1, pcB) - s.pvB) * alphaB
    # (sub-step mean valve pressure: second order in the fill, which sets the kiss time)
    pmA = 0.5 * (pvA + s.pvA)
    pmB = 0.5 * (pvB + s.pvB)
    sA = s.sA
    sB = s.sB
    s.sA = _max(sA + h * (pmA - (_min(pmA, k.ppreA) if sA <= 0.0 else s.pA)) * k.invRA, 0.0)
    s.sB = _max(sB + h * (pmB - (_min(pmB, k.ppreB) if sB <= 0.0 else s.pB)) * k.invRB, 0.0)
    s.pvA = pvA
    s.pvB = pvB
    # idle governor integral (clamped)
    s.gov = _clip(s.gov + h * k.ki * s.gov_err, 0.0, k.gmax)
    # velocities
    we0, wt0, wc0, ww0, v0 = s.we, s.wt, s.wc, s.ww, s.v
    we1 = we0 + h * s.ae
    wt1 = wt0 + h * s.qd1
    wc1 = wc0 + h * s.qd2
    ww1 = ww0 + h * s.aw
    tb = 0.0
    if s.tbrk > 0.0:  # service brakes: friction at the wheel, which they hold rather than reverse
        dw = h * s.tbrk / k.Jw
        if ww1 > dw:
            tb = s.tbrk
            ww1 = ww1 - dw
        elif ww1 < -dw:
            tb = -s.tbrk
            ww1 = ww1 + dw
        else:
            tb = ww1 * k.Jw / h
            ww1 = 0.0
    v1 = v0 + h * s.av
    # energy (sub-step mean speeds, pre-projection)
    wr0 = s.wr
    sl0 = s.slB
    wr1 = k.g1 * wc1 - k.g * wt1
    sl1 = wt1 - wc1
    dws1 = wc1 * k.inv_fd - ww1
    vs1 = k.r * ww1 - v1
    dwsm = hh * (s.dws + dws1)
    vm = hh * (v0 + v1)
    s.E_engine_work = s.E_engine_work + s.te * hh * (we0 + we1)
    s.E_tc_loss = s.E_tc_loss + hh * (s.timp * (we0 + we1) - s.tt * (wt0 + wt1))
    s.E_a_loss = s.E_a_loss + s.TA * hh * (wr0 + wr1)
    s.E_b_loss = s.E_b_loss + s.TB * hh * (sl0 + sl1)
    s.E_damp_loss = s.E_damp_loss + k.cs * s.dws * dwsm
    s.E_tire_loss = s.E_tire_loss + s.fx * hh * (s.vs + vs1)
    s.E_road_work = s.E_road_work + s.froad * vm
    s.E_pe = s.E_pe + s.fgrade_v * vm
    s.E_brk_loss = s.E_brk_loss + tb * hh * (ww0 + ww1)
    s.th = s.th + dwsm
    s.x = s.x + vm
    s.kap = s.kap + h * k.inv_sigma * (s.vs - abs(v0) * s.kap)
    # stick: slip crossing zero within the sub-step -> lock if static capacity suffices
    lA = s.lockA
    lB = s.lockB
    cA = lA == 0.0 and wr0 * wr1 <= 0.0 and wr0 != 0.0
    cB = lB == 0.0 and sl0 * sl1 <= 0.0 and sl0 != 0.0
    ok2 = abs(s.TA2) <= s.capAs and abs(s.TB2) <= s.capBs
    nA = cA and (ok2 if (lB != 0.0 or cB) else abs(s.TA1) <= s.capAs)
    nB = cB and (ok2 if (lA != 0.0 or cA) else abs(s.TB1) <= s.capBs)
    if nA:
        lA = lA + 1.0
    if nB:
        lB = lB + 1.0
    # project onto the constraints of the (new) lock set
    wcB = wc1 - k.uB2_G * sl1
    wcA = wc1 - k.uA2_G * wr1
    if lB != 0.0:
        wt2 = 0.0 if lA != 0.0 else wcB
        wc2 = wt2
    elif lA != 0.0:
        wt2 = wcA * k.g1_g
        wc2 = wcA
    else:
        wt2 = wt1
        wc2 = wc1
    ke1 = k.m11 * wt1 * wt1 + 2.0 * k.m12 * wt1 * wc1 + k.m22 * wc1 * wc1
    ke2 = k.m11 * wt2 * wt2 + 2.0 * k.m12 * wt2 * wc2 + k.m22 * wc2 * wc2
    dke = 0.5 * (ke1 - ke2)
    a_only = 1.0 if (nA and not nB) else 0.0
    s.E_a_loss = s.E_a_loss + a_only * dke
    s.E_b_loss = s.E_b_loss + (1.0 - a_only) * dke
    s.lockA = lA
    s.lockB = lB
    s.we = we1
    s.wt = wt2
    s.wc = wc2
    s.ww = ww1
    s.v = v1
    s.t = s.t + h
    evaluate(k, s, tx, ty, tsl, tn)


@njit(cache=True)
def step(K, S, TX, TY, TSL, TN, DBUF, DPOS, DLEN, i, ia, ib, dt):
    """Variant i: hold the valve currents (A) for dt seconds, in round(dt / h) fixed
    sub-steps of the nominal length h (at least one; the lag follows an odd length)."""
    k, s = K[i], S[i]
    h_nom = k.h_nom
    n = int(round(dt / h_nom))
    if n < 1:
        n = 1
    h = dt / n
    alphaA, alphaB = k.alphaA, k.alphaB
    if abs(h - h_nom) > 1e-12 * h_nom:
        alphaA = 1.0 - math.exp(-h / k.tauA)
        alphaB = 1.0 - math.exp(-h / k.tauB)
    pa = _min(k.gainA * _clip(ia, 0.0, k.imaxA), k.plineA)
    pb = _min(k.gainB * _clip(ib, 0.0, k.imaxB), k.plineB)
    t_end = s.t + dt     # one rounding per step: time does not depend on substeps
    tx, ty, tsl, tn = TX[i], TY[i], TSL[i], TN[i]
    dbuf, dpos, dlen = DBUF[i], DPOS[i], DLEN[i]
    for _ in range(n):
        advance(k, s, tx, ty, tsl, tn, dbuf, dpos, dlen, pa, pb, h, alphaA, alphaB)
    s.t = t_end


@njit(cache=True)
def step_all(K, S, TX, TY, TSL, TN, DBUF, DPOS, DLEN, ia, ib, dt):
    for i in range(K.shape[0]):
        step(K, S, TX, TY, TSL, TN, DBUF, DPOS, DLEN, i, ia[i], ib[i], dt)


@njit(cache=True)
def outputs(K, S, i, y):
    """Variant i's outputs into y (OUTPUT_FIELDS order; flags as 0/1)."""
    s = S[i]
    y[0] = s.t
    y[1] = s.thr
    y[2] = s.we
    y[3] = s.te
    y[4] = s.wt
    y[5] = s.tt
    y[6] = s.wc
    y[7] = s.slB
    y[8] = s.wr
    y[9] = s.pA * 1e-3
    y[10] = s.pB * 1e-3
    y[11] = s.TA
    y[12] = s.TB
    y[13] = 1.0 if s.lockA != 0.0 else 0.0
    y[14] = 1.0 if s.lockB != 0.0 else 0.0
    y[15] = s.tload
    y[16] = s.ts
    y[17] = s.ww
    y[18] = s.v
    y[19] = s.av
    y[20] = s.TB * s.slB
    y[21] = 0.0
    y[22] = s.thr
    y[23] = s.brake_bar
    y[24] = s.selector


@njit(cache=True)
def energy(K, S, i, e):
    """Variant i's energy ledger into e (ENERGY_FIELDS order)."""
    k, s = K[i], S[i]
    e[0] = s.E_engine_work
    e[1] = s.E_tc_loss
    e[2] = s.E_a_loss
    e[3] = s.E_b_loss
    e[4] = s.E_damp_loss
    e[5] = s.E_tire_loss
    e[6] = s.E_brk_loss
    e[7] = s.E_road_work
    e[8] = s.E_pe
    wt, wc = s.wt, s.wc
    e[9] = 0.5 * (k.Je * s.we * s.we
                  + k.m11 * wt * wt + 2.0 * k.m12 * wt * wc + k.m22 * wc * wc
                  + k.Jw * s.ww * s.ww + k.m * s.v * s.v + k.ks * s.th * s.th)


@njit(cache=True)
def set_inputs(K, S, TX, TY, TSL, TN, i, pedal_pct, brake_bar, selector, grade_rad):
    """Variant i's inputs from outside, held until set again: the accelerator pedal (%; < 0:
    back to the scenario's throttle profile), the service brake pressure (bar), the selector
    (DBC value) and the road's grade (rad: its weight, the tyre's load and rolling force)."""
    k, s = K[i], S[i]
    s.pedal = pedal_pct
    s.brake_bar = _max(brake_bar, 0.0)
    s.selector = selector
    c = math.cos(grade_rad)
    s.fgrade_v = k.mg * math.sin(grade_rad)
    s.froll_v = k.froll_cos * c
    s.dfz_v = k.dfz_cos * c
    evaluate(k, s, TX[i], TY[i], TSL[i], TN[i])


@njit(cache=True)
def evaluate_at(K, S, TX, TY, TSL, TN, i):
    """Re-evaluate variant i's algebraic quantities after its state was set from outside."""
    evaluate(K[i], S[i], TX[i], TY[i], TSL[i], TN[i])


@njit(cache=True)
def lookup(TX, TY, TSL, TN, i, j, x):
    """Table j of variant i at x (T_FULL, T_K, T_TR, T_MUA, T_MUB)."""
    return _interp(x, TX[i], TY[i], TSL[i], TN[i], j)


def warm_up() -> None:
    """Compile (or load from the cache) every compiled function, once, before any loop."""
    from .params import PlantParams
    a = build([PlantParams()])
    step(*a, 0, 1.0, 0.0, NOMINAL_DT_S)
    step_all(*a, np.ones(1), np.zeros(1), NOMINAL_DT_S)
    outputs(a.k, a.s, 0, np.zeros(N_OUT))
    energy(a.k, a.s, 0, np.zeros(len(ENERGY_FIELDS)))
    evaluate_at(a.k, a.s, a.tx, a.ty, a.tsl, a.tn, 0)
    set_inputs(a.k, a.s, a.tx, a.ty, a.tsl, a.tn, 0, -1.0, 0.0, SELECTOR_D, 0.0)
    lookup(a.tx, a.ty, a.tsl, a.tn, 0, T_MUB, 1.0)

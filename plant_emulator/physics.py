"""Plant physics, written once for scalar (float) and batch (numpy) use.

Every function takes an ops namespace ``o`` (plant_emulator._ops.SCALAR or ARRAY), a
constants object ``K`` (derived from PlantParams, floats or arrays of shape (N,)) and a
state object ``S`` (attributes, floats or arrays).

Degrees of freedom: engine+impeller w_e; planetary q = (w_t, w_c) (turbine/sun, carrier =
output; ring w_r = (1+g) w_c - g w_t); wheel w_w; vehicle v; shaft twist th; tyre slip
state k; road distance x.  Actuators: per valve a delay line + first-order lag state p_v,
per element a fill state s (see FrictionElementParams).  Idle governor integral.

Integration: fixed sub-step h.  ``evaluate`` computes every algebraic quantity at the
current state (torques, pressures, lock decisions), ``advance`` takes one explicit
(symplectic-ordered) Euler step with those torques and re-evaluates.  Stick-slip:

* locked elements are constraints (brake A: w_r = 0, clutch B: w_t - w_c = 0); the
  constraint torques are solved exactly for the current lock set from
  M qdd = Q - a_A T_A - a_B T_B, a_A = (-g, 1+g), a_B = (1, -1) (both locked: 2x2 solve,
  gearbox held).  If a required torque exceeds the static capacity the element unlocks
  (both locked: the one with the larger torque/capacity ratio first) and slips in the
  direction of that torque with the kinetic capacity.
* a slipping element whose slip crosses zero within a sub-step locks if its static
  capacity carries the constraint torque of the new lock set; the velocities are
  projected onto the constraint (momentum-consistent, M-orthogonal), the kinetic energy
  removed is booked as that element's friction loss.

Energy: each torque's work uses the sub-step mean speed (w0 + w1)/2; for explicit Euler
with torques held over the sub-step this makes sum(work) equal the change of kinetic
energy exactly (M symmetric).  The only residual is the shaft spring's O(h^2) term.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

from .params import PlantParams

RPM = math.pi / 30.0


def derive(p: PlantParams, h: float) -> dict:
    """Flat dict of derived constants (floats) and tables ((xp, fp) pairs, key 'tab_*')."""
    e, tc, dl = p.engine, p.torque_converter, p.driveline
    d: dict = {}
    # engine
    d["Je"] = e.inertia_kg_m2
    d["tab_full"] = (tuple(v * RPM for v in e.full_load_speed_rpm),
                     tuple(v * e.torque_scale for v in e.full_load_torque_nm))
    d["f0"], d["f1"], d["f2"] = (e.friction_c0_nm, e.friction_c1_nm_s_per_rad,
                                 e.friction_c2_nm_s2_per_rad2)
    d["xc_per_w"] = e.part_load_shape / (e.part_load_ref_rpm * RPM)
    d["w_idle"] = e.idle_speed_rpm * RPM
    d["kp"], d["ki"], d["gmax"] = (e.idle_gov_kp_nm_s_per_rad, e.idle_gov_ki_nm_per_rad,
                                   e.idle_gov_max_torque_nm)
    d["w_cut"] = e.fuel_cut_rpm * RPM
    d["inv_lim_band"] = 1.0 / ((e.fuel_cut_rpm - e.limiter_start_rpm) * RPM)
    # torque converter
    d["cap"] = tc.capacity_scale
    d["tab_k"] = (tc.k_factor_sr, tc.k_factor_rad_s_per_sqrt_nm)
    d["tab_tr"] = (tc.torque_ratio_sr, tc.torque_ratio)
    d["sr_c"] = tc.k_factor_sr[-1]
    d["cf_c"] = 1.0 / tc.k_factor_rad_s_per_sqrt_nm[-1] ** 2
    d["cf_slope"] = d["cf_c"] / (1.0 - d["sr_c"])
    d["kover"] = tc.overrun_capacity_ratio
    d["w_min"] = tc.min_speed_rad_s
    # planetary
    g = dl.gamma
    J_in = dl.turbine_inertia_kg_m2 + dl.sun_other_inertia_kg_m2
    Ir = dl.ring_inertia_kg_m2
    J_out = dl.carrier_inertia_kg_m2
    m11 = J_in + g * g * Ir
    m12 = -g * (1 + g) * Ir
    m22 = J_out + (1 + g) ** 2 * Ir
    det = m11 * m22 - m12 * m12
    i11, i12, i22 = m22 / det, -m12 / det, m11 / det
    d["g"], d["g1"], d["g1_g"] = g, 1 + g, (1 + g) / g
    d["m11"], d["m12"], d["m22"] = m11, m12, m22
    d["i11"], d["i12"], d["i22"] = i11, i12, i22
    aA, aB = (-g, 1 + g), (1.0, -1.0)
    uA = (i11 * aA[0] + i12 * aA[1], i12 * aA[0] + i22 * aA[1])
    uB = (i11 * aB[0] + i12 * aB[1], i12 * aB[0] + i22 * aB[1])
    Gaa = aA[0] * uA[0] + aA[1] * uA[1]
    Gab = aA[0] * uB[0] + aA[1] * uB[1]
    Gbb = aB[0] * uB[0] + aB[1] * uB[1]
    d["uA1"], d["uA2"], d["uB1"], d["uB2"] = uA[0], uA[1], uB[0], uB[1]
    d["Gaa"], d["Gab"], d["Gbb"] = Gaa, Gab, Gbb
    d["idet"] = 1.0 / (Gaa * Gbb - Gab * Gab)
    d["uA2_G"], d["uB2_G"] = uA[1] / Gaa, uB[1] / Gbb
    d["inv_fd"] = 1.0 / dl.final_drive_ratio
    # friction elements and valves
    for tag, el, va in (("A", p.brake_a, p.valve_a), ("B", p.clutch_b, p.valve_b)):
        fs = el.spring_force_n * el.spring_force_scale
        pk = fs / el.piston_area_m2
        d["rn" + tag] = el.radius_m * el.friction_surfaces * el.mu_scale
        d["area" + tag] = el.piston_area_m2
        d["fs" + tag] = fs
        d["tab_mu" + tag] = (el.mu_slip_rad_s, el.mu)
        d["mus" + tag] = el.mu_static
        d["pk" + tag] = pk
        d["ppre" + tag] = pk * el.spring_preload_fraction
        d["dpk" + tag] = pk * (1.0 - el.spring_preload_fraction)
        rfill = 1e6 * el.fill_time_s_at_1mpa            # Pa.s per unit stroke
        d["invR" + tag] = 1.0 / rfill
        d["Kc" + tag] = rfill / el.chamber_tau_s        # Pa per unit s beyond kiss
        d["gain" + tag] = va.gain_kpa_per_a * 1e3 * va.gain_scale
        d["imax" + tag] = va.max_current_a
        d["pline" + tag] = va.line_pressure_kpa * 1e3
        d["alpha" + tag] = 1.0 - math.exp(-h / va.tau_s)
        d["delay" + tag] = int(round(va.dead_time_s / h))
    # shaft, tyre, vehicle, road
    d["ks"], d["cs"] = p.shaft.stiffness_nm_per_rad, p.shaft.damping_nm_s_per_rad
    t, v, r = p.tire, p.vehicle, p.road
    grade = math.radians(r.grade_deg)
    mg = v.mass_kg * r.gravity_m_s2
    d["B"], d["C"], d["E"] = t.magic_b, t.magic_c, t.magic_e
    d["DFz"] = t.magic_d * t.normal_load_fraction * mg * math.cos(grade)
    d["inv_sigma"] = 1.0 / t.relaxation_length_m
    d["clow"] = t.low_speed_damping_n_s_per_m
    d["inv_vlow"] = 1.0 / t.low_speed_threshold_m_s
    d["m"], d["inv_m"] = v.mass_kg, 1.0 / v.mass_kg
    d["r"], d["Jw"] = v.wheel_radius_m, v.wheel_inertia_kg_m2
    d["froll0"] = r.rolling_coeff * mg * math.cos(grade)
    d["fgrade"] = mg * math.sin(grade)
    d["hrcda"] = 0.5 * r.air_density_kg_m3 * r.cd_a_m2
    d["inv_vreg"] = 1.0 / r.rolling_reg_speed_m_s
    # driver
    dr = p.driver
    d["t_launch"] = dr.launch_delay_s
    d["inv_ramp"] = 1.0 / max(dr.throttle_ramp_s, 1e-9)
    d["thr_pct"] = dr.throttle_pct
    return d


def build_constants(o, dicts: list[dict]):
    K = SimpleNamespace()
    for key in dicts[0]:
        if key.startswith("delay"):
            continue
        if key.startswith("tab_"):
            setattr(K, key, o.table([dd[key] for dd in dicts]))
        else:
            setattr(K, key, o.const([dd[key] for dd in dicts]))
    return K


# ----------------------------------------------------------------------------------------
def initial_state(o, K, dicts: list[dict]):
    """Vehicle at rest, engine at idle (governor at its equilibrium torque), 1st gear:
    brake A filled, at line pressure and locked, clutch B empty (s = 0) and open."""
    S = SimpleNamespace()
    c = o.const
    zero = c([0.0 for _ in dicts])
    S.t = zero + 0.0
    S.we = K.w_idle + 0.0
    S.wt = zero + 0.0
    S.wc = zero + 0.0
    S.ww = zero + 0.0
    S.v = zero + 0.0
    S.th = zero + 0.0
    S.kap = zero + 0.0
    S.x = zero + 0.0
    # valve A at line-limited full current, chamber in equilibrium beyond the kiss point
    pA0 = o.minimum(K.gainA * K.imaxA, K.plineA)
    S.pvA = pA0 + 0.0
    S.sA = 1.0 + (pA0 - K.pkA) / K.KcA
    S.pvB = zero + 0.0
    S.sB = zero + 0.0
    S.delA = o.delay([dd["delayA"] for dd in dicts], [min(dd["gainA"] * dd["imaxA"], dd["plineA"]) for dd in dicts])
    S.delB = o.delay([dd["delayB"] for dd in dicts], [0.0 for _ in dicts])
    S.lockA = zero + 1.0
    S.lockB = zero + 0.0
    S.dirA = zero + 0.0
    S.dirB = zero + 0.0
    # governor integral at equilibrium: engine friction + stall impeller torque at idle
    we = K.w_idle
    tfric = K.f0 + K.f1 * we + K.f2 * we * we
    kf = o.interp(zero, K.tab_k)
    S.gov = o.clip(tfric + K.cap * we * we / (kf * kf), 0.0, K.gmax)
    for name in ("engine_work", "tc_loss", "a_loss", "b_loss", "damp_loss", "tire_loss",
                 "road_work", "pe"):
        setattr(S, "E_" + name, zero + 0.0)
    evaluate(o, K, S)
    return S


def evaluate(o, K, S):
    """Algebraic part at the current state.  May unlock elements (updates lock/dir)."""
    W = o.where
    mx = o.maximum
    mn = o.minimum
    ab = o.abs
    sg = o.sign
    itp = o.interp
    t = S.t
    # driver throttle
    thr = K.thr_pct * o.clip((t - K.t_launch) * K.inv_ramp, 0.0, 1.0)
    S.thr = thr
    # engine
    we = S.we
    tfull = itp(we, K.tab_full)
    tfric = K.f0 + K.f1 * we + K.f2 * we * we
    xc = K.xc_per_w * mx(we, 0.5 * K.w_idle)
    phi = (1.0 - o.exp(-0.01 * thr / xc)) / (1.0 - o.exp(-1.0 / xc))
    fuel = o.clip((K.w_cut - we) * K.inv_lim_band, 0.0, 1.0)
    err = K.w_idle - we
    S.gov_err = err
    tgov = o.clip(S.gov + K.kp * err, 0.0, K.gmax)
    te = fuel * (phi * (tfull + tfric) + tgov) - tfric
    S.te = te
    # torque converter
    wt = S.wt
    wed = mx(we, K.w_min)
    sr = wt / wed
    srd = mn(sr, 1.0)
    kf = itp(srd, K.tab_k)
    cf = W(srd <= K.sr_c, 1.0 / (kf * kf), K.cf_slope * (1.0 - srd))
    srr = mn(we / mx(wt, K.w_min), 1.0)
    kfr = itp(srr, K.tab_k)
    cfr = W(srr <= K.sr_c, 1.0 / (kfr * kfr), K.cf_slope * (1.0 - srr))
    over = sr > 1.0
    timp = K.cap * W(over, -K.kover * cfr * wt * wt, cf * we * we)
    tt = W(over, timp, itp(srd, K.tab_tr) * timp)
    S.sr = sr
    S.timp = timp
    S.tt = tt
    # shaft
    wc = S.wc
    ww = S.ww
    dws = wc * K.inv_fd - ww
    ts = K.ks * S.th + K.cs * dws
    S.dws = dws
    S.ts = ts
    tload = ts * K.inv_fd
    S.tload = tload
    # friction elements: chamber pressure from fill state
    sA = S.sA
    sB = S.sB
    # empty chamber (piston on its stop, s = 0): the valve pressure up to the preload
    pA = W(sA <= 1.0, W(sA <= 0.0, mn(S.pvA, K.ppreA), K.ppreA + K.dpkA * sA),
           K.pkA + (sA - 1.0) * K.KcA)
    pB = W(sB <= 1.0, W(sB <= 0.0, mn(S.pvB, K.ppreB), K.ppreB + K.dpkB * sB),
           K.pkB + (sB - 1.0) * K.KcB)
    S.pA = pA
    S.pB = pB
    capA = K.rnA * mx(K.areaA * pA - K.fsA, 0.0)
    capB = K.rnB * mx(K.areaB * pB - K.fsB, 0.0)
    lA = S.lockA
    lB = S.lockB
    wr = W(lA, 0.0, K.g1 * wc - K.g * wt)     # exactly 0 while locked
    slB = W(lB, 0.0, wt - wc)
    S.wr = wr
    S.slB = slB
    capAk = itp(ab(wr), K.tab_muA) * capA
    capBk = itp(ab(slB), K.tab_muB) * capB
    capAs = K.musA * capA
    capBs = K.musB * capB
    S.capAs = capAs
    S.capBs = capBs
    # generalized forces without element torques, free accelerations
    z1 = K.i11 * tt - K.i12 * tload
    z2 = K.i12 * tt - K.i22 * tload
    zA = K.g1 * z2 - K.g * z1
    zB = z1 - z2
    # both locked: 2x2 constraint torques
    TA2 = (K.Gbb * zA - K.Gab * zB) * K.idet
    TB2 = (K.Gaa * zB - K.Gab * zA) * K.idet
    S.TA2 = TA2
    S.TB2 = TB2
    aTA2 = ab(TA2)
    aTB2 = ab(TB2)
    anyex = lA * lB * mx(aTA2 > capAs, aTB2 > capBs)
    unA = anyex * (aTA2 * capBs >= aTB2 * capAs)
    unB = anyex - unA
    dirA = W(unA, sg(TA2), S.dirA)
    dirB = W(unB, sg(TB2), S.dirB)
    lA = lA - unA
    lB = lB - unB
    # slip direction: sign of the slip, or the stored direction if it was locked/zero
    FA = capAk * W(wr != 0.0, sg(wr), dirA)
    FB = capBk * W(slB != 0.0, sg(slB), dirB)
    # A locked, B slipping
    TA1 = (zA - K.Gab * FB) / K.Gaa
    unA1 = lA * (1.0 - lB) * (ab(TA1) > capAs)
    dirA = W(unA1, sg(TA1), dirA)
    lA = lA - unA1
    FA = W(unA1, capAk * dirA, FA)
    # B locked, A slipping
    TB1 = (zB - K.Gab * FA) / K.Gbb
    unB1 = lB * (1.0 - lA) * (ab(TB1) > capBs)
    dirB = W(unB1, sg(TB1), dirB)
    lB = lB - unB1
    FB = W(unB1, capBk * dirB, FB)
    S.TA1 = TA1
    S.TB1 = TB1
    TA = W(lA, W(lB, TA2, TA1), FA)
    TB = W(lB, W(lA, TB2, TB1), FB)
    S.lockA = lA
    S.lockB = lB
    S.dirA = dirA
    S.dirB = dirB
    S.TA = TA
    S.TB = TB
    S.qd1 = z1 - K.uA1 * TA - K.uB1 * TB
    S.qd2 = z2 - K.uA2 * TA - K.uB2 * TB
    S.ae = (te - timp) / K.Je
    # tyre and road
    v = S.v
    Bk = K.B * S.kap
    fx = K.DFz * o.sin(K.C * o.atan(Bk - K.E * (Bk - o.atan(Bk))))
    vs = K.r * ww - v
    fx = fx + K.clow * mx(1.0 - ab(v) * K.inv_vlow, 0.0) * vs
    froad = K.froll0 * o.tanh(v * K.inv_vreg) + K.hrcda * v * ab(v)
    S.fx = fx
    S.vs = vs
    S.froad = froad
    S.aw = (ts - fx * K.r) / K.Jw
    S.av = (fx - froad - K.fgrade) * K.inv_m


def valve_commands(o, K, ia, ib):
    """Pressure commands (Pa) for the held currents."""
    pa = o.minimum(K.gainA * o.clip(ia, 0.0, K.imaxA), K.plineA)
    pb = o.minimum(K.gainB * o.clip(ib, 0.0, K.imaxB), K.plineB)
    return pa, pb


def advance(o, K, S, pcA, pcB, h):
    """One explicit sub-step of length h with the torques from the last evaluate()."""
    W = o.where
    mx = o.maximum
    mn = o.minimum
    hh = 0.5 * h
    # valves: dead time then first-order lag; chambers: fill state
    pvA = S.pvA + (S.delA.push(pcA) - S.pvA) * K.alphaA
    pvB = S.pvB + (S.delB.push(pcB) - S.pvB) * K.alphaB
    # (sub-step mean valve pressure: second order in the fill, which sets the kiss time)
    pmA = 0.5 * (pvA + S.pvA)
    pmB = 0.5 * (pvB + S.pvB)
    sA = S.sA
    sB = S.sB
    S.sA = mx(sA + h * (pmA - W(sA <= 0.0, mn(pmA, K.ppreA), S.pA)) * K.invRA, 0.0)
    S.sB = mx(sB + h * (pmB - W(sB <= 0.0, mn(pmB, K.ppreB), S.pB)) * K.invRB, 0.0)
    S.pvA = pvA
    S.pvB = pvB
    # idle governor integral (clamped)
    S.gov = o.clip(S.gov + h * K.ki * S.gov_err, 0.0, K.gmax)
    # velocities
    we0, wt0, wc0, ww0, v0 = S.we, S.wt, S.wc, S.ww, S.v
    we1 = we0 + h * S.ae
    wt1 = wt0 + h * S.qd1
    wc1 = wc0 + h * S.qd2
    ww1 = ww0 + h * S.aw
    v1 = v0 + h * S.av
    # energy (sub-step mean speeds, pre-projection)
    wr0 = S.wr
    sl0 = S.slB
    wr1 = K.g1 * wc1 - K.g * wt1
    sl1 = wt1 - wc1
    dws1 = wc1 * K.inv_fd - ww1
    vs1 = K.r * ww1 - v1
    dwsm = hh * (S.dws + dws1)
    vm = hh * (v0 + v1)
    S.E_engine_work = S.E_engine_work + S.te * hh * (we0 + we1)
    S.E_tc_loss = S.E_tc_loss + hh * (S.timp * (we0 + we1) - S.tt * (wt0 + wt1))
    S.E_a_loss = S.E_a_loss + S.TA * hh * (wr0 + wr1)
    S.E_b_loss = S.E_b_loss + S.TB * hh * (sl0 + sl1)
    S.E_damp_loss = S.E_damp_loss + K.cs * S.dws * dwsm
    S.E_tire_loss = S.E_tire_loss + S.fx * hh * (S.vs + vs1)
    S.E_road_work = S.E_road_work + S.froad * vm
    S.E_pe = S.E_pe + K.fgrade * vm
    S.th = S.th + dwsm
    S.x = S.x + vm
    S.kap = S.kap + h * K.inv_sigma * (S.vs - o.abs(v0) * S.kap)
    # stick: slip crossing zero within the sub-step -> lock if static capacity suffices
    lA = S.lockA
    lB = S.lockB
    cA = (1.0 - lA) * (wr0 * wr1 <= 0.0) * (wr0 != 0.0)
    cB = (1.0 - lB) * (sl0 * sl1 <= 0.0) * (sl0 != 0.0)
    pA_ = mx(lA, cA)
    pB_ = mx(lB, cB)
    ok2 = (o.abs(S.TA2) <= S.capAs) * (o.abs(S.TB2) <= S.capBs)
    nA = cA * W(pB_, ok2, o.abs(S.TA1) <= S.capAs)
    nB = cB * W(pA_, ok2, o.abs(S.TB1) <= S.capBs)
    lA = lA + nA
    lB = lB + nB
    # project onto the constraints of the (new) lock set
    wcB = wc1 - K.uB2_G * sl1
    wcA = wc1 - K.uA2_G * wr1
    wt2 = W(lB, W(lA, 0.0, wcB), W(lA, wcA * K.g1_g, wt1))
    wc2 = W(lB, W(lA, 0.0, wcB), W(lA, wcA, wc1))
    ke1 = K.m11 * wt1 * wt1 + 2.0 * K.m12 * wt1 * wc1 + K.m22 * wc1 * wc1
    ke2 = K.m11 * wt2 * wt2 + 2.0 * K.m12 * wt2 * wc2 + K.m22 * wc2 * wc2
    dke = 0.5 * (ke1 - ke2)
    S.E_a_loss = S.E_a_loss + nA * (1.0 - nB) * dke
    S.E_b_loss = S.E_b_loss + (1.0 - nA * (1.0 - nB)) * dke
    S.lockA = lA
    S.lockB = lB
    S.we = we1
    S.wt = wt2
    S.wc = wc2
    S.ww = ww1
    S.v = v1
    S.t = S.t + h
    evaluate(o, K, S)


def kinetic_energy(K, S):
    """All inertias + vehicle + shaft spring energy (J)."""
    wt, wc = S.wt, S.wc
    return 0.5 * (K.Je * S.we * S.we
                  + K.m11 * wt * wt + 2.0 * K.m12 * wt * wc + K.m22 * wc * wc
                  + K.Jw * S.ww * S.ww + K.m * S.v * S.v + K.ks * S.th * S.th)

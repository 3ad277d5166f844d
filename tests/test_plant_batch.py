"""BatchPlant == N scalar Plants (one compiled model, N variants or one), and the step
timing benchmark (printed, not asserted)."""
from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

import plant_emulator as pe
from plant_emulator import BatchPlant, Plant, load_scenario
from plant_emulator.openloop import UpshiftScript
from plant_emulator.params import IntegrationParams

FIELDS = [f.name for f in dataclasses.fields(pe.PlantOutputs) if f.name != "energy"]


def _variants():
    sub = IntegrationParams(substeps=5)          # keeps the test quick; same for all
    nom = load_scenario("nominal")
    heavy = load_scenario("heavy")
    light = load_scenario("light")
    odd = dataclasses.replace(
        nom, name="odd",
        clutch_b=dataclasses.replace(nom.clutch_b, mu_slip_rad_s=(0.0, 150.0, 400.0),
                                     mu=(0.105, 0.125, 0.145), mu_scale=1.05),
        valve_b=dataclasses.replace(nom.valve_b, dead_time_s=0.006, tau_s=0.030),
        valve_a=dataclasses.replace(nom.valve_a, dead_time_s=0.001),
        shaft=dataclasses.replace(nom.shaft, stiffness_nm_per_rad=6000.0),
        vehicle=dataclasses.replace(nom.vehicle, mass_kg=1700.0))
    return [dataclasses.replace(p, integration=sub) for p in (nom, heavy, light, odd)]


def test_batch_matches_scalar_plants():
    ps = _variants()
    scripts = [UpshiftScript(t_shift_s=1.0), UpshiftScript(t_shift_s=1.3),
               UpshiftScript(t_shift_s=0.9), UpshiftScript(t_shift_s=1.1, inertia_current_a=0.4)]
    plants = [Plant(p) for p in ps]
    batch = BatchPlant(ps)
    worst = 0.0
    t_end = max(s.end_s for s in scripts) + 0.1
    for k in range(int(round(t_end * 1000))):
        cmds = [s.command(pl.t_s) for s, pl in zip(scripts, plants)]
        outs = [pl.step(c, 1e-3) for pl, c in zip(plants, cmds)]
        bo = batch.step(np.array([c.valve_a_current_a for c in cmds]),
                        np.array([c.valve_b_current_a for c in cmds]), 1e-3)
        if k % 7 == 0 or k > t_end * 1000 - 3:
            for i, o in enumerate(outs):
                for f in FIELDS:
                    a, b = getattr(o, f), getattr(bo, f)[i]
                    if isinstance(a, bool):
                        assert a == bool(b), (k, i, f)
                    else:
                        err = abs(a - b) / max(1.0, abs(a))
                        worst = max(worst, err)
                        assert err < 1e-9, (k, i, f, a, b)
                for g in dataclasses.fields(pe.EnergyLedger):
                    a, b = getattr(o.energy, g.name), getattr(bo.energy, g.name)[i]
                    assert abs(a - b) <= 1e-9 * max(1.0, abs(a)), (k, i, g.name)
    # every variant shifted
    assert all(o.clutch_b_locked and not o.brake_a_locked for o in outs)
    row = batch.outputs().row(3)
    assert isinstance(row, pe.PlantOutputs) and row.clutch_b_locked is True
    for f in FIELDS:
        a, b = getattr(outs[3], f), getattr(row, f)
        assert type(a) is type(b) and abs(a - b) <= 1e-9 * max(1.0, abs(a)), f
    print(f"\nbatch vs scalar worst relative difference: {worst:.2e}")


def test_batch_variants_keep_their_own_substeps():
    a = load_scenario("nominal")
    b = dataclasses.replace(a, integration=IntegrationParams(substeps=20))
    batch, pa, pb = BatchPlant([a, b]), Plant(a), Plant(b)
    cmd = pe.ValveCommand(1.0, 0.0)
    for _ in range(400):
        bo = batch.step(1.0, 0.0)
        oa, ob = pa.step(cmd), pb.step(cmd)
    assert bo.engine_speed_rad_s[0] == oa.engine_speed_rad_s and bo.engine_speed_rad_s[1] == ob.engine_speed_rad_s
    assert oa.engine_speed_rad_s != ob.engine_speed_rad_s  # 0.1 ms and 0.05 ms sub-steps differ
    with pytest.raises(ValueError, match="at least one"):
        BatchPlant([])


def test_benchmark_scalar_step_and_batch(capsys):
    """Benchmark print only (timing is noisy on shared machines)."""
    plant = Plant(load_scenario("nominal"))
    cmd = pe.ValveCommand(1.0, 0.0)
    for _ in range(200):
        plant.step(cmd, 1e-3)
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        plant.step(cmd, 1e-3)
    scalar_ms = (time.perf_counter() - t0) / n * 1e3
    N = 256
    bp = BatchPlant([load_scenario("nominal")] * N)
    ia, ib = np.ones(N), np.zeros(N)
    t0 = time.perf_counter()
    for _ in range(100):
        bp.step(ia, ib, 1e-3)
    batch_ms = (time.perf_counter() - t0) / 100 * 1e3
    with capsys.disabled():
        print(f"\n[plant benchmark] scalar Plant.step(1 ms, {plant.params.integration.substeps} substeps): "
              f"{scalar_ms:.3f} ms/step; BatchPlant N={N}: {batch_ms:.2f} ms/step "
              f"= {N / batch_ms * 1e3:.0f} variant-steps/s")

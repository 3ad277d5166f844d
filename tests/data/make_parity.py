"""Turn the outputs of `tcu-hil sim --compare` and `tcu-hil sweep` into the parity files in
this folder (see README.md). Reads only what those commands write, so it works on the
outputs of any version of the code:

    tcu-hil sim --compare --out C
    tcu-hil sweep --n 1000 --seed 1 --out S
    python tests/data/make_parity.py --compare C --sweep S [--label TEXT]
"""
from __future__ import annotations

import argparse
import gzip
import json
from pathlib import Path

HERE = Path(__file__).resolve().parent
# the figures each of the nine runs is compared on (full precision, as the summary has them)
RUN_KEYS = ("shift_completed", "inertia_phase_s", "max_abs_slip_error_rad_s", "rms_slip_error_rad_s",
            "max_abs_pressure_est_error_kpa", "lockup_jerk_max_m_s3", "clutch_b_energy_kj", "shift_start_s",
            "inertia_start_s", "lockup_s", "slip_at_inertia_start_rad_s", "slip_at_lockup_rad_s",
            "max_turbine_flare_rad_s", "min_output_torque_nm", "duration_s")
CASE_KEYS = ("max_abs_slip_error_rad_s", "inertia_phase_s", "lockup_jerk_max_m_s3", "shift_completed", "fails")


def nine_runs(compare: Path) -> dict:
    runs = {}
    for d in sorted(p for p in compare.iterdir() if (p / "summary.json").is_file()):
        s = json.loads((d / "summary.json").read_text())
        runs[d.name] = {k: s.get(k) for k in RUN_KEYS}
    if len(runs) != 9:
        raise SystemExit(f"make_parity: expected 9 run folders in {compare}, found {len(runs)}")
    return runs


def sweep_cases(sweep: Path) -> dict:
    r = json.loads((sweep / "sweep.json").read_text())
    return {"n": r["n"], "seed": r["seed"], "base_scenario": r["base_scenario"],
            "controllers": {ctl: {"pass_rate": c["pass_rate"],
                                  "results": [{k: x.get(k) for k in CASE_KEYS} for x in c["results"]]}
                            for ctl, c in r["controllers"].items()}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--compare", type=Path, required=True)
    p.add_argument("--sweep", type=Path, required=True)
    p.add_argument("--label", default="", help="what made the outputs (commit, date)")
    a = p.parse_args()
    (HERE / "parity_compare.json").write_text(json.dumps({"made_by": a.label, "runs": nine_runs(a.compare)},
                                                         indent=1) + "\n")
    data = {"made_by": a.label, **sweep_cases(a.sweep)}
    with gzip.open(HERE / "parity_sweep_n1000_seed1.json.gz", "wt", compresslevel=9) as f:
        f.write(json.dumps(data, separators=(",", ":")) + "\n")


if __name__ == "__main__":
    main()

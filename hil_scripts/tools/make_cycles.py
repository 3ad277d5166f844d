"""Writes the shipped drive cycles (plant_emulator/cycles/*.csv) from their definitions here;
tests/test_drive_cycle.py checks that the files are what this writes.

  python -m hil_scripts.tools.make_cycles

NEDC: the New European Driving Cycle as UNECE Regulation No. 83 (Annex 4a, Appendix 1)
defines it: four elementary urban cycles (ECE-15, 195 s each) and one extra-urban cycle
(EUDC, 400 s), each a list of operations (idle, constant acceleration, steady speed, gear
change). The operations below are the regulation's; the file has the speed once a second.

urban: our own short stop-and-go cycle (2 minutes) for a two-speed gearbox: a launch, a
hard acceleration from 22 km/h (a power-on downshift), off the pedal at 40 km/h in 1st (the
lift-foot upshift), stops from 50 and 35 km/h with braking; docs/drive-cycles.md says which
shift each is for.
"""
from __future__ import annotations

from pathlib import Path

from plant_emulator.cycle import CYCLES_DIR

# (duration s, speed at its end km/h): linear from the speed before. A gear change holds its
# speed, except the ECE's last (35 -> 32 km/h). Checked against the regulation's totals: ECE-15
# 195 s and 1.013 km, EUDC 400 s and 6.955 km (tests/test_drive_cycle.py).
ECE15 = ((11, 0), (4, 15), (8, 15), (2, 10), (3, 0), (21, 0), (5, 15), (2, 15), (5, 32), (24, 32), (8, 10), (3, 0),
         (21, 0), (5, 15), (2, 15), (9, 35), (2, 35), (8, 50), (12, 50), (8, 35), (13, 35), (2, 32), (7, 10), (3, 0),
         (7, 0))
EUDC = ((20, 0), (5, 15), (2, 15), (9, 35), (2, 35), (8, 50), (2, 50), (13, 70), (50, 70), (8, 50), (69, 50),
        (13, 70), (50, 70), (35, 100), (30, 100), (20, 120), (10, 120), (16, 80), (8, 50), (10, 0), (20, 0))
URBAN = ((3, 0), (8, 28), (13, 28), (3, 22), (2, 40), (1, 40), (2, 34), (4, 50), (4, 50), (14, 0), (6, 0), (4, 28), (8, 20), (9, 20),
         (5, 35), (10, 35), (12, 0), (8, 0))

HEADERS = {
    "nedc": ["NEDC (New European Driving Cycle): UNECE Regulation No. 83, Annex 4a, Appendix 1:",
             "4 x ECE-15 urban (195 s) + EUDC extra-urban (400 s), 1180 s, 11.0 km, top speed 120 km/h.",
             "Made by hil_scripts/tools/make_cycles.py from the regulation's operation tables, 1 row a second."],
    "urban": ["urban: a 2-minute stop-and-go cycle of tcu-hil for its two-speed gearbox (docs/drive-cycles.md):",
              "launch, a hard acceleration from 22 km/h, off the pedal at 40 km/h, braked stops from 50 and 35 km/h.",
              "Made by hil_scripts/tools/make_cycles.py, 1 row a second."],
}


def trace(ops, repeat: int = 1, then=()) -> list[tuple[int, float]]:
    """(time s, speed km/h) once a second through the operations."""
    knots = [(0, 0.0)]
    for d, v in list(ops) * repeat + list(then):
        knots.append((knots[-1][0] + d, float(v)))
    out = []
    for (t0, v0), (t1, v1) in zip(knots, knots[1:]):
        for t in range(t0, t1):
            out.append((t, v0 + (v1 - v0) * (t - t0) / (t1 - t0)))
    out.append(knots[-1])
    return out


def csv_text(name: str) -> str:
    rows = trace(ECE15, 4, EUDC) if name == "nedc" else trace(URBAN)
    lines = [f"# {h}" for h in HEADERS[name]] + ["time_s,speed_kmh"]
    lines += [f"{t},{round(v, 2):g}" for t, v in rows]
    return "\n".join(lines) + "\n"


def main(out_dir: Path = CYCLES_DIR) -> None:
    for name in HEADERS:
        (out_dir / f"{name}.csv").write_text(csv_text(name))


if __name__ == "__main__":
    main()

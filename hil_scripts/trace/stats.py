"""Statistics of a decoded trace: message periods and gaps, E2E counters, TCU fault flags
and bus load."""
from __future__ import annotations


import numpy as np

from dbc.busload import frame_bits


from hil_scripts.trace.decode import Decoded
from hil_scripts.trace.reader import GAP_PERIODS


def message_stats(dec: Decoded, db=None) -> dict:
    """Per message: count, mean period, jitter (std), max period, gaps > 3 nominal periods."""
    db = db if db is not None else dec.codec.db
    out = {}
    for m in sorted(db.messages, key=lambda m: m.frame_id):
        log = dec.messages.get(m.name)
        t = np.asarray(log.t if log else [], dtype=float)
        nominal = (m.cycle_time or 0) / 1000.0 or None
        row = {"id": f"0x{m.frame_id:03X}", "frames": int(len(t)), "nominal_period_ms": m.cycle_time or None,
               "mean_period_ms": None, "jitter_ms": None, "min_period_ms": None, "max_period_ms": None,
               "gaps": 0, "gap_examples": []}
        if len(t) > 1:
            d = np.diff(t)
            row.update(mean_period_ms=float(np.mean(d) * 1e3), jitter_ms=float(np.std(d) * 1e3),
                       min_period_ms=float(np.min(d) * 1e3), max_period_ms=float(np.max(d) * 1e3))
            if nominal:
                big = np.flatnonzero(d > GAP_PERIODS * nominal + 1e-6)
                row["gaps"] = int(len(big))
                row["gap_examples"] = [{"after_s": round(float(t[i]), 6), "length_ms": round(float(d[i] * 1e3), 3)}
                                       for i in big[:10]]
        out[m.name] = row
    return out


def e2e_stats(dec: Decoded) -> dict:
    res = {}
    last_t = max((lg.t[-1] for lg in dec.messages.values() if lg.t), default=0.0)
    for name, mon in dec.codec.monitors.items():
        if not mon.received:
            continue  # not on this trace's bus at all (DRIVER_Demand of a run without --driver)
        mon.is_timed_out(last_t)  # a timeout running at the end of the trace counts too
        c = mon.counts()
        res[name] = {"received": c.get("received", 0), "valid": c.get("valid", 0),
                     "crc_errors": c.get("crc_errors", 0), "counter_errors": c.get("counter_errors", 0),
                     "timeouts": c.get("timeouts", 0),
                     "timeout_definition_ms": mon.timeout_s * 1e3}
    return res


FAULT_SIGNALS = ("Fault_SpeedTimeout", "Fault_SpeedE2E", "Fault_PowertrainTimeout", "Fault_PowertrainE2E",
                 "Fault_ShiftAborted", "ShiftInhibit", "ValveSaturated")


def fault_stats(dec: Decoded) -> dict:
    """TCU_Status flags (and PLANT_Truth.ValvesDeenergized): status frames with it set, first time."""
    res = {}
    for msg, sigs in (("TCU_Status", FAULT_SIGNALS), ("PLANT_Truth", ("ValvesDeenergized",))):
        log = dec.messages.get(msg)
        for s in sigs:
            if not log or s not in log.signals:
                res[s] = {"frames_set": 0, "first_s": None}
                continue
            v = np.asarray(log.signals[s])
            on = np.flatnonzero(v != 0)
            res[s] = {"frames_set": int(len(on)), "first_s": round(float(log.t_valid[on[0]]), 6) if len(on) else None}
    log = dec.messages.get("TCU_Status")
    res["LoopOverruns_max"] = int(max(log.signals["LoopOverruns"])) if log and log.signals.get("LoopOverruns") else None
    return res


def bus_load_stats(dec: Decoded, bitrates=(500_000, 1_000_000)) -> dict:
    """Bits on the wire per second of trace (worst-case stuffing, dbc.busload.frame_bits),
    over whole seconds of the frame timestamps (virtual time for lockstep traces)."""
    frames = dec.trace.frames
    t = np.array([float(m.timestamp or 0.0) - dec.t0 for m in frames])
    bits = np.array([frame_bits(min(int(m.dlc), 8), bool(m.is_extended_id)) if not (m.is_error_frame or m.is_fd)
                     else 0 for m in frames], dtype=float)
    span = float(t.max() - t.min()) if len(t) else 0.0
    res = {"bits_definition": "worst-case stuffed classic CAN frame incl. 3-bit inter-frame space (dbc/busload.py)",
           "trace_span_s": span, "per_second": []}
    if span <= 0:
        return res
    whole = int(span // 1.0)
    sec = np.floor((t - t.min()) / 1.0).astype(int)
    per = np.bincount(sec, weights=bits, minlength=whole + 1)
    rows = []
    for i in range(whole):
        rows.append({"second": i, "bits": int(per[i]), **{f"load_{b // 1000}k": per[i] / b for b in bitrates}})
    res["per_second"] = rows
    avg = float(bits.sum() / span)
    res["mean_bits_per_s"] = avg
    for b in bitrates:
        res[f"mean_load_{b // 1000}k"] = avg / b
        res[f"max_load_{b // 1000}k"] = (float(max(r[f"load_{b // 1000}k"] for r in rows)) if rows else avg / b)
    return res

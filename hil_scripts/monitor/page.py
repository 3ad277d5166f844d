"""The monitor's page, one Bokeh document per browser tab: the strip chart of the last seconds
(one figure per panel, one shared time axis in the run's SimTime), the shift phase as a
coloured band, the fault flags, the E2E/SecOC counters with each message's frame rate
against its DBC period and its bus load, and the DTCs (a UDS read, when allowed).

Each tab streams only the rows made since its last update (``ColumnDataSource.stream`` with
rollover), twice a second; the tables are replaced every 2 s (cheap enough for a software-rendered page on a loaded 2-core machine). The strip data is the
model named ``strip`` (``Bokeh.documents[0].get_model_by_name('strip').data``: ``t_s`` and
one column per signal), which the browser test reads."""
from __future__ import annotations

import html
import math

from bokeh.layouts import column, row
from bokeh.models import Button, ColumnDataSource, DataRange1d, Div, HoverTool
from bokeh.palettes import Category10
from bokeh.plotting import figure

STREAM_MS = 500
TABLE_MS = 2000
SHOWN_S = 10.0  # the strip chart's span (the buffer keeps more: a tab opened late fills at once)
PHASE_COLOURS = {"idle": "#d9d9d9", "fill": "#9ecae1", "torque": "#fdae6b", "inertia": "#fd8d3c",
                 "lockup": "#74c476", "abort_ramp": "#e7969c", "abort_return": "#d6616b", "fault": "#d62728"}
MESSAGE_COLUMNS = (("message", "message"), ("id", "ID"), ("frames", "frames"), ("dbc_period_ms", "DBC period [ms]"),
                   ("period_ms", "period [ms]"), ("rate_hz", "rate [Hz]"), ("load_pct", "bus load [%]"),
                   ("e2e_crc", "E2E CRC"), ("e2e_counter", "E2E counter"), ("e2e_timeouts", "E2E timeouts"),
                   ("secoc_rejected", "SecOC rejected"))
NUMERIC = ("period_ms", "rate_hz", "load_pct")


def build(doc, state) -> None:
    """Fill ``doc`` for one tab; ``state`` is the server's MonitorState."""
    view = state.view
    strip = ColumnDataSource({c: [] for c in ["t_s", *view.columns]}, name="strip")
    band = ColumnDataSource({"left": [], "right": [], "colour": [], "phase": []}, name="phase")
    x = DataRange1d(follow="end", follow_interval=SHOWN_S, range_padding=0, only_visible=True)
    figs = []
    for panel in view.panels:
        f = figure(height=170, sizing_mode="stretch_width", x_range=x, title=panel.title, tools="xpan,xwheel_zoom,reset",
                   name=f"panel_{panel.name}", output_backend="canvas")
        for i, s in enumerate(panel.signals):
            f.line("t_s", s, source=strip, legend_label=s, color=Category10[10][i], line_width=1.5)
        f.legend.location, f.legend.click_policy, f.legend.label_text_font_size = "top_left", "hide", "8pt"
        f.add_tools(HoverTool(tooltips=[("t", "@t_s{0.000} s"), *((s, f"@{s}") for s in panel.signals)], mode="vline"))
        figs.append(f)
    ph = figure(height=60, sizing_mode="stretch_width", x_range=x, title="shift phase", tools="", name="panel_phase",
                y_range=(0, 1), x_axis_label="SimTime [s]")
    ph.quad(left="left", right="right", bottom=0, top=1, color="colour", source=band)
    ph.yaxis.visible = False
    phases = Div(text="phases: " + " ".join(f'<span style="background:{c};padding:0 6px">{n}</span>'
                                            for n, c in PHASE_COLOURS.items()))
    flag_table = Div(text="", name="flags", width=420)
    msg_table = Div(text="", name="messages", sizing_mode="stretch_width")
    header = Div(text="", name="header", sizing_mode="stretch_width")
    dtc_div = Div(text="", name="dtcs", width=420)
    button = Button(label="Read DTCs (UDS 0x19)" if state.allow_uds else "DTC read not allowed (--allow-uds)",
                    disabled=not state.allow_uds, button_type="primary", width=260, name="read_dtcs")
    button.on_click(lambda: state.read_dtcs())
    cursor = {"n": 0}

    def stream() -> None:
        cols, cursor["n"], lost = view.buffer.since(cursor["n"])
        if lost:
            strip.data, band.data = cols, _band(cols, view, None)
        elif cols["t_s"]:
            last = strip.data["t_s"][-1] if len(strip.data["t_s"]) else None
            strip.stream(cols, rollover=view.buffer.capacity)
            band.stream(_band(cols, view, last), rollover=view.buffer.capacity)

    def tables() -> None:
        header.text = _header(state)
        flag_table.text = _html_table(("flag", "now", "frames set"),
                                      [(n, f["value"], f["frames_set"]) for n, f in view.flags.items()])
        msg_table.text = _html_table([t for _, t in MESSAGE_COLUMNS],
                                     [[_cell(k, r[k]) for k, _ in MESSAGE_COLUMNS] for r in view.table])
        dtc_div.text = state.dtc_html()

    stream()
    tables()
    doc.add_periodic_callback(stream, STREAM_MS)
    doc.add_periodic_callback(tables, TABLE_MS)
    doc.title = "tcu-hil monitor"
    doc.add_root(column(header, *figs, ph, phases, row(column(Div(text="<b>fault flags</b>"), flag_table),
                                               column(Div(text="<b>DTCs</b>"), button, dtc_div)),
                        Div(text="<b>messages: rate against the DBC period, bus load, E2E / SecOC</b>"), msg_table,
                        sizing_mode="stretch_width", name="monitor"))


def _band(cols: dict, view, last_t) -> dict:
    """One quad per row, from the previous row's time to its own, in its phase's colour."""
    ts = cols["t_s"]
    left = [last_t if last_t is not None else (ts[0] - view.buffer.bucket_s if ts else 0.0)] + ts[:-1]
    names = [view.phase_name(p) for p in cols["ShiftPhase"]]
    return {"left": left, "right": list(ts), "colour": [PHASE_COLOURS.get(n, "#969696") for n in names],
            "phase": names}


def _cell(key: str, v):
    return "" if v is None else f"{v:.2f}" if key in NUMERIC else v


def _html_table(head, rows) -> str:
    """A plain HTML table (a Div's text): cheaper to redraw every 2 s than a DataTable."""
    cells = lambda tag, r: "".join(f"<{tag} style='padding:1px 8px;text-align:left'>{html.escape(str(c))}</{tag}>"  # noqa: E731
                                   for c in r)
    body = "".join(f"<tr>{cells('td', r)}</tr>" for r in rows)
    return f"<table style='border-collapse:collapse;font-size:13px'><tr>{cells('th', head)}</tr>{body}</table>"


def _header(state) -> str:
    v = state.view
    t = "—" if not math.isfinite(v.t_s) else f"{v.t_s:.3f} s"
    cpu = "—" if v.cpu_percent is None else f"{v.cpu_percent:.0f} %"
    n = sum(v.frames.values())
    c = v.codec
    return (f"<b>tcu-hil monitor</b> &nbsp; bus: {html.escape(state.bus_desc)} &nbsp; profile "
            f"<b>{v.profile.name}</b>{' (SecOC verified)' if c.has_key else ''} &nbsp; SimTime <b>{t}</b> &nbsp; "
            f"frames {n} &nbsp; unknown {c.unknown_frames} &nbsp; malformed {c.malformed_frames} &nbsp; "
            f"monitor CPU {cpu} &nbsp; passive: sends nothing{' but a DTC read you click' if state.allow_uds else ''}")

"""The monitor's server: one process, one thread for the bus and the pages. Tornado's IOLoop
drains the bus every 10 ms into the BusView (python-can's recv(0) until the queue is empty;
the socket buffer holds the frames between) and serves the Bokeh application on a listening
socket. The socket is bound here, or handed in already bound (``tcu-hil run --monitor``
binds it on the host's loopback before the run enters its private network namespace, so a
browser on the host reaches a monitor that listens to a bus only that namespace has). The
DTC read runs on a worker thread, one at a time, when a page asks and ``allow_uds`` says so.
"""
from __future__ import annotations

import html
import json
import signal
import socket
import threading
import time
from functools import partial
from pathlib import Path

DRAIN_MS = 10
TICK_MS = 1000
SLICE_S = 0.02  # the longest the bus holds the loop before the pages get their turn


class BoundedDrain:
    """The frames queued on the bus, for at most SLICE_S at a time: a monitor that falls
    behind (a loaded machine, a lockstep run stepping faster than real time) still serves its
    pages, and catches up in the slices that follow (the socket buffer holds the frames)."""

    def __init__(self, bus, handle, loop) -> None:
        self.recv, self.handle, self.loop = bus.recv, handle, loop
        self.pending = False

    def __call__(self) -> None:
        self.pending = False
        t_end = time.perf_counter() + SLICE_S
        while time.perf_counter() < t_end:
            frame = self.recv(0)
            if frame is None:
                return
            self.handle(frame)
        if not self.pending:  # more queued: go on right after the pages' turn
            self.pending = True
            self.loop.add_callback(self)

    def rest(self, limit_s: float = 1.0) -> None:
        """At the stop: what is queued, for up to limit_s (the nodes may still be sending)."""
        t_end = time.perf_counter() + limit_s
        while time.perf_counter() < t_end and (frame := self.recv(0)) is not None:
            self.handle(frame)


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port); host 127.0.0.1 unless given. One-line ValueError."""
    host, _, port = str(text).rpartition(":")
    try:
        n = int(port)
        if not 0 <= n <= 65535:
            raise ValueError
    except ValueError:
        raise ValueError(f"--monitor {text!r}: expected [HOST:]PORT with PORT 0..65535 (0: any free port)") from None
    return (host.strip("[]") or "127.0.0.1"), n


def bind(text: str) -> socket.socket:
    """A listening TCP socket at ``[HOST:]PORT`` (one line naming it if that fails)."""
    host, port = parse_address(text)
    try:
        info = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
        sock = socket.socket(info[0], socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(info[4])
        sock.listen(128)
    except OSError as exc:
        raise OSError(f"monitor: cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    sock.setblocking(False)
    return sock


def url_of(sock: socket.socket) -> str:
    host, port = sock.getsockname()[:2]
    return f"http://{'[' + host + ']' if ':' in host else host}:{port}/"


class MonitorState:
    """What every page of one monitor shares: the bus view, the DTC read and its result."""

    def __init__(self, view, bus_desc: str, *, allow_uds: bool, bus_options=None) -> None:
        self.view, self.bus_desc, self.allow_uds, self.bus_options = view, bus_desc, allow_uds, bus_options
        self.dtc_reads = 0
        self._dtc = "<i>not read</i>" if allow_uds else "<i>the monitor was started without --allow-uds: it sends nothing</i>"
        self._lock = threading.Lock()
        self._busy = False

    def read_dtcs(self) -> None:
        """Start one DTC read (ReadDTCInformation 0x19 02, 04) on a thread, unless one runs."""
        if not self.allow_uds:
            return
        with self._lock:
            if self._busy:
                return
            self._busy = True
            self._dtc = "<i>reading ...</i>"
        threading.Thread(target=self._read, name="dtc-read", daemon=True).start()

    def _read(self) -> None:
        from hil_scripts.uds.client import open_tester, read_dtcs
        t = time.strftime("%H:%M:%S")
        try:
            with open_tester(self.bus_options, request_timeout_s=3.0) as client:
                dtcs = read_dtcs(client, mask=0x2F)
            rows = "".join(f"<tr><td>{d['code']}</td><td>{html.escape(d['text'])}</td><td>0x{d['status']:02X}</td>"
                           f"<td>{', '.join(d['status_bits'])}</td></tr>" for d in dtcs)
            text = (f"<table><tr><th>DTC</th><th>text</th><th>status</th><th>bits</th></tr>{rows}</table>" if dtcs
                    else "no DTC stored (status mask 0x2F)") + f"<br><small>read at {t}</small>"
        except Exception as exc:  # the page says what failed; the monitor goes on
            text = f"DTC read failed at {t}: {html.escape(' '.join(str(exc).split()) or type(exc).__name__)}"
        with self._lock:
            self._dtc, self._busy = text, False
            self.dtc_reads += 1

    def dtc_html(self) -> str:
        with self._lock:
            return self._dtc


def serve(bus, state: MonitorState, sock: socket.socket, *, ready_file: Path | None = None,
          stats: Path | None = None, on_url=None) -> None:
    """Serve until SIGINT/SIGTERM; then write ``stats`` (frames, CPU, counters)."""
    from bokeh.application import Application
    from bokeh.application.handlers.function import FunctionHandler
    from bokeh.server.server import BaseServer
    from bokeh.server.tornado import BokehTornado
    from tornado.httpserver import HTTPServer
    from tornado.ioloop import IOLoop, PeriodicCallback

    from hil_scripts.monitor.page import build

    loop = IOLoop.current()
    host, port = sock.getsockname()[:2]
    origins = ["*"] if host in ("0.0.0.0", "::") else [f"{h}:{port}" for h in {host, "localhost", "127.0.0.1"}]
    app = BokehTornado({"/": Application(FunctionHandler(partial(build, state=state)))},
                       extra_websocket_origins=origins)
    http = HTTPServer(app)
    http.add_sockets([sock])
    server = BaseServer(loop, app, http)
    server.start()
    view = state.view
    drain = BoundedDrain(bus, view.on_message_received, loop)
    t0, cpu0 = time.monotonic(), time.process_time()
    PeriodicCallback(drain, DRAIN_MS).start()
    PeriodicCallback(lambda: view.tick(time.monotonic()), TICK_MS).start()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: loop.add_callback_from_signal(loop.stop))
    if on_url:
        on_url(url_of(sock))
    if ready_file:
        ready_file.touch()
    try:
        loop.start()
    finally:
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, signal.SIG_IGN)
        drain.rest()
        server.stop()
        if stats:
            wall = time.monotonic() - t0
            stats.write_text(json.dumps({
                "frames": sum(view.frames.values()), "wall_s": round(wall, 3),
                "cpu_s": round(time.process_time() - cpu0, 3),
                # while frames came (start-up and idle seconds left out)
                "cpu_percent": round(100 * view.busy_cpu_s / view.busy_wall_s, 1) if view.busy_wall_s else None,
                "dtc_reads": state.dtc_reads, "codec": view.codec.counts(), "flags": view.flags,
                "messages": view.table}, indent=2) + "\n")

"""The DTC memory's file (``--nvm FILE``): JSON, written atomically (a temporary file in the
same directory, fsync, rename over the old one, fsync of the directory), so a TCU killed in
mid-write leaves the old memory or the new one, never a mix. Writes happen on a background
thread, never in the 1 ms loop: the loop hands over the latest record and goes on; a record
not yet written when a newer one comes is replaced by it."""
from __future__ import annotations

import json
import os
import sys
import threading
from pathlib import Path

__all__ = ["load_memory", "write_atomically", "NvmWriter"]


def load_memory(path: Path, prog: str = "tcu") -> dict | None:
    """The stored record, or None (no file yet). An unreadable or corrupt file is reported in
    one line and the memory starts empty, as an ECU whose NVM checksum fails does. A write a
    kill interrupted leaves its temporary file: removed here."""
    for tmp in path.parent.glob(f".{path.name}.tmp*"):
        tmp.unlink(missing_ok=True)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except OSError as exc:
        print(f"{prog}: warning: DTC memory {path}: cannot read ({exc.strerror}); starting empty",
              file=sys.stderr, flush=True)
        return None
    try:
        data = json.loads(text)
        if not isinstance(data, dict):
            raise ValueError("not a JSON object")
        return data
    except ValueError as exc:
        print(f"{prog}: warning: DTC memory {path}: expected a JSON record, got unreadable content "
              f"({str(exc).splitlines()[0]}); starting empty", file=sys.stderr, flush=True)
        return None


def write_atomically(path: Path, data: dict) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=1, sort_keys=True)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    try:
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass  # a directory that cannot be fsynced (some filesystems): the rename is still atomic


class NvmWriter:
    def __init__(self, path: Path, prog: str = "tcu") -> None:
        self.path, self.prog = Path(path), prog
        self.writes = 0
        self.errors = 0
        self._latest: dict | None = None
        self._cv = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="nvm-writer", daemon=True)
        self._thread.start()

    def submit(self, data: dict) -> None:
        with self._cv:
            self._latest = data
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._latest is None and not self._closed:
                    self._cv.wait()
                data, self._latest = self._latest, None
                if data is None:
                    return
            self._write(data)

    def _write(self, data: dict) -> None:
        try:
            write_atomically(self.path, data)
            self.writes += 1
        except OSError as exc:
            self.errors += 1
            if self.errors == 1:
                print(f"{self.prog}: warning: DTC memory {self.path}: cannot write ({exc.strerror})",
                      file=sys.stderr, flush=True)

    def close(self, final: dict | None = None) -> None:
        """Write ``final`` (or what is pending) and stop the thread."""
        with self._cv:
            if final is not None:
                self._latest = final
            self._closed = True
            self._cv.notify()
        self._thread.join(timeout=5.0)

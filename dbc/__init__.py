"""The tcu-hil message set: the DBC file (the interface contract) and helpers around it.

``load_database()`` returns the shipped DBC, loaded once (strict mode) and cached.
``load_dbc(path)`` loads any DBC file and turns every failure into one ValueError line.
"""
from __future__ import annotations

import functools
import os
import warnings
from pathlib import Path

import cantools
from cantools.database.can import Database

DBC_PATH = Path(__file__).with_name("tcu_hil.dbc")

__all__ = ["DBC_PATH", "load_database", "load_dbc"]


def load_dbc(path: str | os.PathLike) -> Database:
    """Load a DBC file in strict mode; raise ValueError naming the file and the reason."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"DBC file {path}: expected an existing file, found none")
    try:
        with warnings.catch_warnings():
            # cantools warns (not raises) on some oddities; a contract file must be clean.
            warnings.simplefilter("error")
            db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
    except Exception as exc:  # cantools raises several unrelated types on bad input
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise ValueError(f"DBC file {path}: not a valid DBC: {reason}") from exc
    if not isinstance(db, Database):
        raise ValueError(f"DBC file {path}: expected a CAN database, got {type(db).__name__}")
    return db


@functools.lru_cache(maxsize=8)
def _load_cached(resolved: str) -> Database:
    return load_dbc(resolved)


def load_database(path: str | os.PathLike | None = None) -> Database:
    """The message set (default: the shipped ``tcu_hil.dbc``), cached per file.

    The returned object is shared: treat it as read-only.
    """
    return _load_cached(str(Path(path or DBC_PATH).resolve()))

"""SQLite store of a campaign's trials: one row per finished trial, written as it finishes.

The store is what makes a campaign resumable: the runner writes each chunk of
finished trials in one transaction (write-ahead log, so a process killed with
SIGKILL leaves every committed trial intact and the half-written one rolled
back), and on restart it simulates only the indices that are missing.

A ``meta`` table holds the campaign fingerprint (verification/campaign.py
:func:`fingerprint`): a store is never resumed with a campaign whose trials
would come out differently.

Rows hold the trial's root seed, its parameters, metrics and margins (JSON,
floats written with repr so they read back bit-identical) and, optionally, its
time series in a deterministic compressed encoding (zlib of a JSON header and
the raw little-endian arrays), so that equal results give equal bytes.
"""
from __future__ import annotations

import json
import sqlite3
import zlib
from pathlib import Path
from typing import Iterator, NamedTuple

import numpy as np

from plants.checks import InputError

__all__ = ["StoredTrial", "TrialStore", "StoreError", "encode_series", "decode_series"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS trials (
    idx INTEGER PRIMARY KEY,
    root_seed INTEGER NOT NULL,
    params TEXT NOT NULL,
    metrics TEXT NOT NULL,
    margins TEXT NOT NULL,
    passed INTEGER NOT NULL,
    series BLOB
);
"""


class StoreError(InputError):
    """A store that does not belong to this campaign, or is not a trial store."""


class StoredTrial(NamedTuple):
    index: int
    root_seed: int
    params: dict            #: parameter path -> value (SI)
    metrics: dict           #: metric key -> value (SI) or None
    margins: dict           #: requirement name -> margin (dimensionless) or None
    passed: bool
    series: dict | None     #: name -> 1-D array, or None


def _clean(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if v is None:
            out[k] = None
        else:
            f = float(v)
            out[k] = f
    return out


def _dumps(d: dict) -> str:
    # NaN/inf are kept (Python's JSON dialect) so a blown-up trial stays visible
    return json.dumps(_clean(d), sort_keys=True, allow_nan=True)


def encode_series(series: dict | None) -> bytes | None:
    """Deterministic compressed encoding of a dict of arrays (None stays None)."""
    if series is None:
        return None
    header, chunks = {}, []
    for name in sorted(series):
        a = np.ascontiguousarray(np.asarray(series[name]))
        a = a.astype(a.dtype.newbyteorder("<"), copy=False)
        header[name] = [a.dtype.str, list(a.shape)]
        chunks.append(a.tobytes())
    head = json.dumps(header, sort_keys=True).encode()
    return zlib.compress(len(head).to_bytes(8, "little") + head + b"".join(chunks), 6)


def decode_series(blob: bytes | None) -> dict | None:
    if blob is None:
        return None
    raw = zlib.decompress(blob)
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8:8 + n])
    pos, out = 8 + n, {}
    for name, (dt, shape) in header.items():
        dtype = np.dtype(dt)
        size = dtype.itemsize * int(np.prod(shape, dtype=np.int64))
        out[name] = np.frombuffer(raw[pos:pos + size], dtype=dtype).reshape(shape).copy()
        pos += size
    return out


class TrialStore:
    """One campaign's trials in an SQLite file (created on first use).

    ``fingerprint``: if given, a new store records it and an existing one must
    match it, else :class:`StoreError`.  Use as a context manager, or call close().
    """

    def __init__(self, path, *, fingerprint: str | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._db = sqlite3.connect(str(self.path), timeout=30.0)
            # WAL: a killed writer loses only its open transaction; NORMAL is durable against process crashes
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.executescript(_SCHEMA)
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: not a trial store: {exc}") from None
        if fingerprint is not None:
            have = self.meta("fingerprint")
            if have is None:
                self.set_meta("fingerprint", fingerprint)
            elif have != fingerprint:
                self.close()
                raise StoreError(
                    f"{self.path}: holds trials of a different campaign or code version (fingerprint {have[:12]}…, "
                    f"this one {fingerprint[:12]}…): use another --out/--db, or delete the store to start again")

    # meta ---------------------------------------------------------------------------------
    def meta(self, key: str) -> str | None:
        row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if row is None else row[0]

    def set_meta(self, key: str, value: str) -> None:
        with self._db:
            self._db.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, str(value)))

    # trials -------------------------------------------------------------------------------
    def put(self, trials: list[StoredTrial]) -> None:
        """Write ``trials`` in one transaction (all or none)."""
        rows = [(int(t.index), int(t.root_seed), _dumps(t.params), _dumps(t.metrics), _dumps(t.margins),
                 int(bool(t.passed)), encode_series(t.series)) for t in trials]
        with self._db:
            self._db.executemany(
                "INSERT OR REPLACE INTO trials (idx, root_seed, params, metrics, margins, passed, series) "
                "VALUES (?, ?, ?, ?, ?, ?, ?)", rows)

    def done(self) -> set[int]:
        """Indices already stored."""
        return {r[0] for r in self._db.execute("SELECT idx FROM trials")}

    def count(self) -> int:
        return self._db.execute("SELECT COUNT(*) FROM trials").fetchone()[0]

    def _row(self, r, with_series) -> StoredTrial:
        return StoredTrial(index=r[0], root_seed=r[1], params=json.loads(r[2]), metrics=json.loads(r[3]),
                           margins=json.loads(r[4]), passed=bool(r[5]),
                           series=decode_series(r[6]) if with_series else None)

    def get(self, index: int, *, with_series: bool = True) -> StoredTrial:
        r = self._db.execute("SELECT idx, root_seed, params, metrics, margins, passed, series FROM trials "
                             "WHERE idx = ?", (int(index),)).fetchone()
        if r is None:
            raise KeyError(index)
        return self._row(r, with_series)

    def trials(self, *, with_series: bool = False, limit: int | None = None) -> Iterator[StoredTrial]:
        """Stored trials in index order (indices below ``limit`` only, if given)."""
        cols = "idx, root_seed, params, metrics, margins, passed, " + ("series" if with_series else "NULL")
        q = f"SELECT {cols} FROM trials" + ("" if limit is None else " WHERE idx < ?") + " ORDER BY idx"
        for r in self._db.execute(q, () if limit is None else (int(limit),)):
            yield self._row(r, with_series)

    def raw_rows(self) -> list[tuple]:
        """Every stored row as raw values (for exact comparisons)."""
        return self._db.execute("SELECT idx, root_seed, params, metrics, margins, passed, series FROM trials "
                                "ORDER BY idx").fetchall()

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

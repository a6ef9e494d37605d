"""``tracks.csv.gz``: frame-ordered chunks formatted in parallel, one gzip member each.

Formatting millions of rows is the slow part of writing the tracks; here every
character is placed by a compiled loop over the rows (:func:`format_rows`: fixed
decimals, no per-value Python formatting), each chunk becomes one gzip member
(members concatenate to a valid gzip file), and :class:`CsvWriter` hands the chunks
to forked processes through bounded queues, so memory stays flat.
"""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pandas as pd
from numba import njit

from heapseg.errors import InputError

__all__ = ["CsvWriter", "csv_part", "format_rows"]


def csv_part(path: Path, k: int, chunk: pd.DataFrame, decimals: dict | None = None) -> None:
    """One chunk as one gzip member (members concatenate to a valid gzip file).

    With ``decimals`` (column -> decimals for the float columns; the others integers or
    strings) the text is built by :func:`format_rows`, a few times faster than
    :meth:`pandas.DataFrame.to_csv`; the values read back are the same."""
    with gzip.open(path.parent / f".{path.name}.part{k:07d}", "wb", compresslevel=1) as fh:
        if k == 0:
            fh.write((",".join(chunk.columns) + "\n").encode())
        floats = [c for c in chunk.columns if decimals and c in decimals]
        if decimals is not None and all(np.isfinite(chunk[c].to_numpy(float)).all() for c in floats):
            kinds = [("f", chunk[c].to_numpy(float), decimals[c]) if c in decimals
                     else (("i" if chunk[c].dtype.kind in "iu" else "s"), chunk[c].to_numpy(), 0)
                     for c in chunk.columns]
            fh.write(format_rows(kinds))
        else:
            # values are rounded beforehand (tracks_chunks): shortest repr, no per-value formatting
            fh.write(chunk.to_csv(index=False, header=False, lineterminator="\n").encode())


def format_rows(cols) -> bytes:
    """CSV body (no header) of columns: ``cols`` is a list of ``(kind, values, decimals)``
    with kind ``"i"`` (integers), ``"f"`` (floats written with ``decimals`` fixed decimals,
    rounded half to even as :func:`numpy.rint`) or ``"s"`` (strings from a small set).
    Every character is placed by a compiled loop over the rows (:func:`_write_rows`): no
    per-value Python formatting."""
    n = len(cols[0][1])
    if n == 0:
        return b""
    k = len(cols)
    q = np.empty((n, k), np.int64)
    dec = np.zeros(k, np.int64)
    is_str = np.zeros(k, np.bool_)
    names: list[bytes] = []
    for c, (kind, v, d) in enumerate(cols):
        if kind == "s":
            cats, code = np.unique(np.asarray(v).astype(str), return_inverse=True)
            q[:, c] = code.ravel() + len(names)
            names += [t.encode() for t in cats]
            is_str[c] = True
        elif kind == "i":
            q[:, c] = np.asarray(v).astype(np.int64)
        else:
            q[:, c] = np.rint(np.asarray(v, float) * 10.0 ** d).astype(np.int64)
            dec[c] = d
    width = max([len(t) for t in names] + [1])
    table = np.zeros((max(1, len(names)), width), np.uint8)
    tlen = np.zeros(max(1, len(names)), np.int64)
    for j, t in enumerate(names):
        table[j, :len(t)] = np.frombuffer(t, np.uint8)
        tlen[j] = len(t)
    # at most 20 digits + sign + point per number, the longest name per string, + separator
    room = int(((~is_str) * (22 + dec) + is_str * width + 1).sum())
    buf = np.empty(n * room, np.uint8)
    used = _write_rows(q, dec, is_str, table, tlen, buf)
    return buf[:used].tobytes()


@njit(cache=True, nogil=True)
def _write_rows(q, dec, is_str, table, tlen, buf):
    """Write the rows of ``q`` (scaled integers; string codes where ``is_str``) into ``buf``
    as CSV text; returns the bytes written."""
    n, k = q.shape
    digits = np.empty(24, np.uint8)
    pos = 0
    for r in range(n):
        for c in range(k):
            v = q[r, c]
            if is_str[c]:
                for j in range(tlen[v]):
                    buf[pos] = table[v, j]
                    pos += 1
            else:
                if v < 0:
                    buf[pos] = 45  # '-'
                    pos += 1
                    v = -v
                d = dec[c]
                nd = 0
                while True:  # digits, least significant first
                    digits[nd] = 48 + v % 10
                    v //= 10
                    nd += 1
                    if v == 0 and nd > d:
                        break
                for j in range(nd - 1, -1, -1):
                    if j == d - 1:
                        buf[pos] = 46  # '.'
                        pos += 1
                    buf[pos] = digits[j]
                    pos += 1
            buf[pos] = 44 if c < k - 1 else 10  # ',' or '\n'
            pos += 1
    return pos


def _csv_worker(path, queue, decimals):
    while True:
        item = queue.get()
        if item is None:
            break
        csv_part(Path(path), *item, decimals)


class CsvWriter:
    """Write frame-ordered chunks of a gzip CSV; text formatting (the slow part) is done by
    ``n_proc`` forked processes, each chunk a gzip member, concatenated in order at the end.
    Bounded queues keep memory flat."""

    def __init__(self, path, background: bool = True, n_proc: int = 2, decimals: dict | None = None):
        self.path = Path(path)
        self.decimals = decimals
        self.k = 0
        self.procs, self.queues = [], []
        if background:
            import multiprocessing as mp

            ctx = mp.get_context("fork")
            for _ in range(n_proc):
                q = ctx.Queue(maxsize=2)
                pr = ctx.Process(target=_csv_worker, args=(str(self.path), q, decimals), daemon=True)
                pr.start()
                self.procs.append(pr)
                self.queues.append(q)

    def write(self, chunk: pd.DataFrame) -> None:
        if self.procs:
            self.queues[self.k % len(self.queues)].put((self.k, chunk))
        else:
            csv_part(self.path, self.k, chunk, self.decimals)
        self.k += 1

    def close(self) -> None:
        for q in self.queues:
            q.put(None)
        for pr in self.procs:
            pr.join()
        if any(pr.exitcode != 0 for pr in self.procs):
            raise InputError(f"could not write {self.path} (disk full?)")
        import shutil

        with open(self.path, "wb") as out:
            for k in range(self.k):
                part = self.path.parent / f".{self.path.name}.part{k:07d}"
                with open(part, "rb") as fh:
                    shutil.copyfileobj(fh, out)
                part.unlink()

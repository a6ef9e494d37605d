"""``tracks.parquet``: the tracks table written chunk by chunk and read back.

Columns :data:`TRACK_COLUMNS` (typed, zstd-compressed); :class:`TracksWriter` writes one
row group per chunk (flat memory for long videos), :func:`read_tracks` reads a file and
:func:`load_tracks` a ``heap-ptv track`` folder with its ``kinematics.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from heapseg.errors import InputError

__all__ = ["TRACK_COLUMNS", "TRACKS_FILE", "TracksWriter", "write_tracks", "read_tracks", "load_tracks"]



#: columns of the tracks table (trackpy's frame, particle, x, y; heapseg's surface frame and species)
TRACK_COLUMNS = ["frame", "particle", "x", "y", "xs", "zs", "species", "species_conf", "p_light"]



TRACKS_FILE = "tracks.parquet"



def _tracks_schema(species: list[str]):
    return pa.schema([("frame", pa.int64()), ("particle", pa.int64()), ("x", pa.float64()),
                      ("y", pa.float64()), ("xs", pa.float64()), ("zs", pa.float64()),
                      ("species", pa.dictionary(pa.int8(), pa.string())), ("species_conf", pa.float32()),
                      ("p_light", pa.float32())])



class TracksWriter:
    """``tracks.parquet`` written chunk by chunk (one row group each; zstd): memory flat.

    Call :meth:`write` for each chunk of rows (columns :data:`TRACK_COLUMNS`),
    then :meth:`close`.

    Parameters
    ----------
    path : str or Path
        The parquet file to write (replaced if it exists).
    """

    def __init__(self, path):
        self.path = Path(path)
        self._w = None

    def write(self, chunk: pd.DataFrame) -> None:
        table = pa.Table.from_pandas(chunk[TRACK_COLUMNS], preserve_index=False)
        table = table.cast(_tracks_schema([]))
        if self._w is None:
            self._w = pq.ParquetWriter(self.path, table.schema, compression="zstd")
        self._w.write_table(table)

    def close(self) -> None:
        if self._w is not None:
            self._w.close()
            self._w = None



def write_tracks(path, tracks: pd.DataFrame) -> None:
    """Write a tracks table as ``tracks.parquet`` (typed columns, zstd).

    Parameters
    ----------
    path : str or Path
        Output file.
    tracks : pandas.DataFrame
        Rows with the columns :data:`TRACK_COLUMNS`.
    """
    w = TracksWriter(path)
    try:
        for a in range(0, max(len(tracks), 1), 500_000):
            w.write(tracks.iloc[a:a + 500_000])
    finally:
        w.close()



def _iter_raw(path, rows_per_chunk: int = 50_000):
    """Rows a :class:`Tracker` sink saved (a sequence of float arrays ``frame, particle, x, y,
    is_bright_species, species_conf``), concatenated into chunks."""
    buf, n = [], 0

    with open(path, "rb") as fh:
        while True:
            try:
                a = np.load(fh)
            except (EOFError, ValueError):
                break
            buf.append(a)
            n += len(a)
            if n >= rows_per_chunk:
                yield np.concatenate(buf)
                buf, n = [], 0
    if buf:
        yield np.concatenate(buf)



def _folder_files(folder) -> tuple[Path, dict]:
    folder = Path(folder)
    tp, kp = folder / TRACKS_FILE, folder / "kinematics.json"
    for f in (tp, kp):
        if not f.is_file():
            raise InputError(f"not a heap-ptv track folder (missing {f.name}): {folder}")
    try:
        meta = json.loads(kp.read_text())
    except (ValueError, OSError) as exc:
        raise InputError(f"cannot read {kp}: {exc}") from None
    return tp, meta



def read_tracks(path, columns=None) -> pd.DataFrame:
    """Read ``tracks.parquet`` as a DataFrame (in one call).

    Parameters
    ----------
    path : str or Path
        The parquet file.
    columns : list of str, optional
        Only these columns (default all).

    Returns
    -------
    tracks : pandas.DataFrame
        One row per detection (columns :data:`TRACK_COLUMNS`).

    Raises
    ------
    heapseg.errors.InputError
        If the file cannot be read as parquet.
    """
    try:
        return pq.read_table(path, columns=columns).to_pandas()
    except (OSError, ValueError) as exc:  # pyarrow's errors derive from these
        raise InputError(f"cannot read {path}: {exc}") from None



def load_tracks(folder) -> tuple[pd.DataFrame, dict]:
    """Read the tracks and the summary of a ``heap-ptv track`` folder (in memory).

    Parameters
    ----------
    folder : str or Path
        A folder holding ``tracks.parquet`` and ``kinematics.json``.

    Returns
    -------
    tracks : pandas.DataFrame
        The tracks; the summary is also its ``attrs["heapseg"]`` (read by
        :func:`heapseg.kinematics.compute_kinematics`).
    meta : dict
        ``kinematics.json``.

    Raises
    ------
    heapseg.errors.InputError
        If a file is missing or unreadable.
    """
    tp, meta = _folder_files(folder)
    tracks = read_tracks(tp)
    tracks.attrs["heapseg"] = meta
    return tracks, meta

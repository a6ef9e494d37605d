"""Tracking any granular video in the image frame (``surface=None``, ``--surface none``).

Without a heap there is no free surface to follow and no flowing layer below it: the
whole frame (or the region of interest) is located and linked, and the result is the
tracks table with a plain binned velocity field in image coordinates, ``x`` to the right
and ``y`` down the image.  The heap kinematics (the layer thickness δ, the decay k, the
flux q and the diffusivity D of the flowing layer, paper §3) are not measured: the
summary says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field as dc_field

import numpy as np
import pandas as pd

from heapseg.errors import InputError
from heapseg.io import write_json

__all__ = ["NOT_MEASURED", "ImageField", "image_field", "write_image_field", "IMAGE_FIELD_FILE"]

#: what the summary says about the heap kinematics of an image-frame run
NOT_MEASURED = ("not measured: tracked in the image frame (surface none), with no free surface and no "
                "flowing layer; delta, k, q and D of the layer need a heap and its surface")

IMAGE_FIELD_FILE = "image_field.csv"


@dataclass(frozen=True)
class ImageField:
    """Tracks in the image frame: the binned velocity field and the summary.

    Attributes
    ----------
    summary : dict
        ``kinematics.json``: ``frame = "image"``, units, diameter, counts, bin size,
        ``heap_kinematics`` (:data:`NOT_MEASURED`), the locator's polarity.
    field : DataFrame
        ``x, y`` (bin centres), ``u, v`` (mean velocity along x and down the image),
        ``n`` (frame-to-frame displacements in the bin); output units.
    """

    summary: dict
    field: pd.DataFrame = dc_field(repr=False)

    @property
    def n_tracks(self) -> int:
        return int(self.summary["n_tracks"])

    def to_dict(self) -> dict:
        """The summary (what ``kinematics.json`` holds)."""
        return dict(self.summary)


def image_field(chunks, meta: dict, bin_d: float) -> tuple[ImageField, int]:
    """The velocity field of tracks in the image frame, streamed chunk by chunk.

    Parameters
    ----------
    chunks : iterable of DataFrame
        The tracks table (``frame, particle, x, y``, image pixels) in frame order.
    meta : dict
        The tracking summary (units, ``px_size``, ``fps``, ``frame_step``, ``diameter_px``).
    bin_d : float
        Side of the square bins, particle diameters.

    Returns
    -------
    (ImageField, int)
        The result and the number of rows seen.
    """
    si = meta.get("units") == "m,s"
    lu = float(meta["px_size"]) if si else 1.0
    tu = 1.0 / float(meta["fps"]) if si else 1.0
    side = float(bin_d) * float(meta["diameter_px"])  # pixels
    sums: dict = {}
    last = pd.DataFrame(columns=["frame", "x", "y"], dtype=float)
    n_rows, particles = 0, set()
    for t in chunks:
        n_rows += len(t)
        particles.update(np.unique(t["particle"]).tolist())
        a = pd.concat([last.reset_index(), t[["particle", "frame", "x", "y"]]], ignore_index=True)
        a = a.sort_values(["particle", "frame"], kind="stable")
        p, fr = a["particle"].to_numpy(), a["frame"].to_numpy(float)
        x, y = a["x"].to_numpy(float), a["y"].to_numpy(float)
        same = p[1:] == p[:-1]
        dt = np.diff(fr)[same]
        xm, ym = 0.5 * (x[1:] + x[:-1])[same], 0.5 * (y[1:] + y[:-1])[same]
        u, v = np.diff(x)[same] / dt, np.diff(y)[same] / dt
        ix, iy = np.floor(xm / side).astype(np.int64), np.floor(ym / side).astype(np.int64)
        g = pd.DataFrame({"ix": ix, "iy": iy, "u": u, "v": v}).groupby(["ix", "iy"])
        for key, s in g.agg(u=("u", "sum"), v=("v", "sum"), n=("u", "size")).iterrows():
            acc = sums.setdefault(key, [0.0, 0.0, 0])
            acc[0] += s["u"]
            acc[1] += s["v"]
            acc[2] += int(s["n"])
        last = a.groupby("particle")[["frame", "x", "y"]].last()
    if n_rows == 0:
        raise InputError("no particles could be tracked in the image frame")
    rows = [((i + 0.5) * side * lu, (j + 0.5) * side * lu, su / n * lu / tu, sv / n * lu / tu, n)
            for (i, j), (su, sv, n) in sorted(sums.items())]
    fld = pd.DataFrame(rows, columns=["x", "y", "u", "v", "n"])
    summary = {"frame": "image", "heap_kinematics": NOT_MEASURED, "units": meta["units"],
               "diameter": meta["diameter"], "diameter_px": meta["diameter_px"], "fps": meta.get("fps"),
               "px_size": meta.get("px_size"), "frame_step": meta.get("frame_step", 1),
               "n_frames": meta["n_frames"], "n_tracks": len(particles), "n_rows": n_rows,
               "bin": side * lu, "video": meta.get("video"),
               "field": {"x": "bin centre, right", "y": "bin centre, down the image",
                         "u": "mean velocity along x", "v": "mean velocity down the image"}}
    return ImageField(summary, fld), n_rows


def write_image_field(folder, res: ImageField) -> None:
    """``image_field.csv`` and ``kinematics.json`` of ``res`` into ``folder``."""
    res.field.to_csv(folder / IMAGE_FIELD_FILE, index=False)
    write_json(folder / "kinematics.json", res.summary)

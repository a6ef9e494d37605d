"""The deposit profile c_l(x): binning the calibrated rectified strip in x.

Each rectified column has one streamwise coordinate (§2b); bins in x_norm
average whole columns (columns straddling a bin edge count with the fraction
that lies in the bin).  Per bin the table gives

* ``x_norm``: bin centre (0 at the box's upstream edge, 1 downstream);
* ``c_light_raw``: calibrated light fraction of the bin's mean grey level, unclipped;
* ``c_light``: the same clipped to [0, 1];
* ``stderr``: standard error of ``c_light_raw`` from the scatter between
  ``n_blocks`` (16, at least 2 px thick) horizontal slabs of the box.  It is the
  uncertainty of c_l(x) as a property of the deposit, i.e. it includes which
  beads happened to be deposited: on the synthetic stills (d = 10 px, a 60 px
  box) (c_light_raw - expected)/stderr has an RMS of about 1.05 against the
  requested profile, and the stderr is within a few percent of the binomial
  sampling error of the beads in the bin;
* ``n_px``: the number of image pixels (area) the bin averages;
* ``x_m``: the bin centre's streamwise distance from the box's upstream edge in
  metres, measured along the surface, when the pixel size is known.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from heapseg.errors import InputError

__all__ = ["make_bin_edges", "column_weights", "profile_table", "COLUMNS"]

COLUMNS = ["x_norm", "c_light", "c_light_raw", "stderr", "n_px"]


def make_bin_edges(bins=20, bin_width=None, length_m=None, n_cols_px: float = math.inf) -> np.ndarray:
    """Bin edges in x_norm, from a bin count or a bin width in metres.

    Parameters
    ----------
    bins : int
        Number of equal bins over [0, 1] (ignored when ``bin_width`` is given).
    bin_width : float, optional
        Bin width in metres along the surface; needs ``length_m``.  The box is
        divided into ``round(length_m / bin_width)`` equal bins.
    length_m : float, optional
        Streamwise length of the box in metres.
    n_cols_px : float
        Box width in image columns: a bin may not be narrower than one column.
    """
    if bin_width is not None:
        bw = float(bin_width)
        if not (math.isfinite(bw) and bw > 0):
            raise InputError(f"--bin-width must be > 0 metres, got {bin_width}")
        if length_m is None:
            raise InputError("--bin-width (metres) needs the pixel size (--px-size)")
        n = int(round(length_m / bw))
        if n < 1:
            raise InputError(f"--bin-width {bw:g} m is wider than the box ({length_m:.4g} m long)")
    else:
        try:
            n = int(bins)
        except (TypeError, ValueError):
            raise InputError(f"--bins must be a positive integer, got {bins!r}") from None
        if n != bins or n < 1:
            raise InputError(f"--bins must be a positive integer, got {bins!r}")
    if n > n_cols_px:
        raise InputError(f"{n} bins are narrower than one image column (the box is {n_cols_px:.0f} px wide)")
    return np.linspace(0.0, 1.0, n + 1)


def column_weights(width: int, edges) -> np.ndarray:
    """(n_bins, width) overlap of each rectified column [j/width, (j+1)/width] with each bin."""
    edges = np.asarray(edges, dtype=float)
    lo = np.arange(width) / width
    hi = (np.arange(width) + 1) / width
    ov = np.minimum(hi[None, :], edges[1:, None]) - np.maximum(lo[None, :], edges[:-1, None])
    return np.clip(ov, 0.0, None) * width          # fraction of each column in each bin


def profile_table(strip: np.ndarray, calibration, edges, *, box_height_px: float, box_width_px: float,
                  length_px: float, px_size=None, n_blocks: int = 16) -> pd.DataFrame:
    """Bin a rectified deposit strip (rows x columns of grey levels) into the profile.

    Per bin k (columns j with overlap weights w_kj) the normalised grey level is

        s_k = sum_j w_kj (I_j - I_h,j) / sum_j w_kj (I_l,j - I_h,j),

    the column-by-column calibration of §2b summed over the bin: each column's
    c_j = (I_j - I_h,j)/(I_l,j - I_h,j) counts with the weight of its reference
    contrast, i.e. of the bead area it holds, so s_k is the light fraction of
    the bead area in the bin, and a column that is mostly gap or wall (no
    contrast) cannot blow up.  Then c_light_raw = c(s_k) (identity for two points).

    Parameters
    ----------
    strip : ndarray (height, width)
        Rectified deposit, grey levels.
    calibration : imaging.calibrate.Calibration
        Reference grey levels per column (or constant) and c(s).
    edges : ndarray
        Bin edges in x_norm.
    box_height_px, box_width_px : float
        Box size in image pixels (vertical height, horizontal width), for ``n_px``.
    length_px : float
        Streamwise length of the box (its top edge) in pixels, for ``x_m``.
    px_size : float, optional
        Metres per pixel.
    n_blocks : int
        Horizontal slabs for the standard error (fewer if they would be thinner than 2 px).
    """
    strip = np.asarray(strip, dtype=float)
    height, width = strip.shape
    w = column_weights(width, edges)                               # (nbins, W)
    if np.any(w.sum(axis=1) <= 0):
        raise InputError("a bin holds no rectified column; use fewer bins")
    ih = np.broadcast_to(np.asarray(calibration.i_heavy, float), (width,))
    il = np.broadcast_to(np.asarray(calibration.i_light, float), (width,))
    den = w @ (il - ih)                                            # (nbins,)
    contrast = float(np.mean(il - ih))
    bad = np.nonzero(np.abs(den) < 0.25 * abs(contrast) * w.sum(axis=1))[0]
    if bad.size:
        k = int(bad[0])
        raise InputError(f"heavy and light references are not clearly different in bin {k} "
                         f"(x_norm {edges[k]:.3f}-{edges[k + 1]:.3f}): check the references' framing, "
                         f"lighting and the box")
    nb = max(2, min(int(n_blocks), height, int(box_height_px // 2)))   # slabs >= 2 image px thick
    slabs = np.array_split(np.arange(height), nb)
    slab_cols = np.stack([strip[idx].mean(axis=0) for idx in slabs]) - ih[None, :]   # (nb, W)
    slab_rows = np.array([len(idx) for idx in slabs], dtype=float)
    s_slab_bin = (slab_cols @ w.T) / den[None, :]                  # (nb, nbins)
    wr = slab_rows / slab_rows.sum()
    s_bin = wr @ s_slab_bin
    c_raw = calibration.concentration(s_bin)
    c_slab = calibration.concentration(s_slab_bin)
    # weighted standard error of the mean of the slabs' values
    mean_slab = wr @ c_slab
    var = (wr[:, None] * (c_slab - mean_slab[None, :]) ** 2).sum(axis=0) / (1 - (wr ** 2).sum())
    stderr = np.sqrt(var * (wr ** 2).sum())
    centres = 0.5 * (edges[1:] + edges[:-1])
    n_px = np.rint(w.sum(axis=1) / width * box_width_px * box_height_px).astype(int)
    df = pd.DataFrame({
        "x_norm": centres,
        "c_light": np.clip(c_raw, 0.0, 1.0),
        "c_light_raw": c_raw,
        "stderr": stderr,
        "n_px": n_px,
    })
    if px_size is not None:
        df["x_m"] = centres * length_px * float(px_size)
    return df

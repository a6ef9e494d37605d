"""Plain reference estimators on exact trajectories (issue 17: truth never from ``heapseg.ptv``).

Each is a few lines of numpy/pandas, written independently of the estimator it checks
(different binning, different way of removing the mean motion).
"""

from __future__ import annotations

import numpy as np
import pandas as pd


def plain_long_time_D(tracks: pd.DataFrame, delta: float, d: float, lags=(120, 200), x_max: float | None = None):
    """Long-time normal diffusivity of the flowing grains: per-frame residuals about the mean
    normal velocity of their species and depth slab (d/2 slabs), summed along each track; the
    slope of the residual MSD between two long lags, ``(M(n2) - M(n1)) / (2 (n2 - n1))``.
    Only starts in the interior (two diameters from the surface and from -delta) of particles
    that stay flowing over the whole lag."""
    t = tracks.sort_values(["particle", "frame"])
    p = t["particle"].to_numpy()
    f = t["frame"].to_numpy()
    z = t["zs"].to_numpy(float)
    x = t["xs"].to_numpy(float)
    fl = t["flowing"].to_numpy(bool)
    sp = (t["species"].to_numpy() == "light").astype(int)
    nxt = np.r_[(p[1:] == p[:-1]) & (f[1:] == f[:-1] + 1), False]
    dz = np.where(nxt, np.r_[z[1:] - z[:-1], 0.0], np.nan)
    slab = np.floor(z / (0.5 * d)).astype(int)
    key = slab * 2 + sp
    ok = nxt & fl
    df = pd.DataFrame({"key": key[ok], "dz": dz[ok]})
    wbar = df.groupby("key")["dz"].mean()
    r = np.where(ok, dz - wbar.reindex(key).fillna(0).to_numpy(), np.nan)
    out = {}
    # cumulative residual per track (NaN where the step is not flowing: breaks)
    cum = np.zeros(len(t))
    for_breaks = ~np.isfinite(r)
    rr = np.where(for_breaks, 0.0, r)
    cs = np.cumsum(rr)
    bad_cum = np.cumsum(for_breaks.astype(int))
    cum = np.r_[0.0, cs[:-1]]            # residual sum before row i (track-local via differences)
    bc = np.r_[0, bad_cum[:-1]]
    keyf = p.astype(np.int64) * (f.max() + 10) + f
    for n in lags:
        j = np.searchsorted(keyf, keyf + n)
        j = np.minimum(j, len(keyf) - 1)
        good = (keyf[j] == keyf + n) & fl & (z < -2 * d) & (z > -delta + 2 * d)
        if x_max is not None:
            good &= x < x_max
        good &= (bc[j] - bc) == 0         # no non-flowing step in between
        disp = cum[j][good] - cum[good]
        out[n] = (float(np.mean(disp ** 2)), int(good.sum()))
    (n1, (m1, _)), (n2, (m2, c2)) = list(out.items())[:2]
    return (m2 - m1) / (2.0 * (n2 - n1)), out

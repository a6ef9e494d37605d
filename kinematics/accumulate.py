"""Streaming sums of the kinematic fields and the non-affine MSD (memory flat in frames).

:class:`FieldAccumulator` takes tracks window by window (as ``heap-ptv track`` streams
them, or in one call from :func:`heapseg.kinematics.compute_kinematics`) and keeps only
per-bin sums: the lag-1 velocities for the fields u(x, z), w(x, z) of eqs. 3.1-3.2, and for
the lags of :func:`lag_grid` the normal displacements whose residual variance is the
non-affine mean-square displacement of §3d.  Turning the sums into fields, profiles and D
is :mod:`heapseg.kinematics.result`'s and :mod:`heapseg.kinematics.diffusion`'s job.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from numba import njit

from heapseg.errors import InputError
from heapseg.kinematics.fields import MAX_LAG_FRAMES, Bins, bin_edges

__all__ = ["lag_grid", "FieldAccumulator", "N_GROUPS"]

#: tracks are summed in this many groups (particle id modulo N_GROUPS) for the residual
#: path of D, so that its error and interval come from resampling tracks (whole groups of
#: independent tracks), not from the correlated pairs of one track
N_GROUPS = 16

#: the species' mean normal velocity subtracted along the path is pooled in this many
#: streamwise blocks of the range (eq. 3.2's w depends on depth only; the species' drift
#: changes slowly along the heap)
X_BLOCKS = 4


def lag_grid(max_lag: int) -> np.ndarray:
    """Lags (frames) at which the MSD is accumulated: 1..8, then ~1.19x apart up to ``max_lag``.

    Parameters
    ----------
    max_lag : int
        Longest lag, frames (at least 1).

    Returns
    -------
    lags : ndarray of int64
        Increasing, distinct, ending at ``max_lag``.

    Examples
    --------
    >>> lag_grid(20).tolist()
    [1, 2, 3, 4, 5, 6, 7, 8, 10, 11, 13, 16, 19, 20]
    """
    max_lag = max(1, int(max_lag))
    lags = set(range(1, min(8, max_lag) + 1))
    v = 8.0
    while v < max_lag:
        v *= 2 ** 0.25
        lags.add(min(int(round(v)), max_lag))
    return np.array(sorted(lags), dtype=np.int64)



def _species_codes(values, table: dict) -> np.ndarray:
    """Small integer code per species label (0 or 1), stable across calls through ``table``."""
    if values is None:
        return None
    if isinstance(getattr(values, "dtype", None), pd.CategoricalDtype):  # (per category, not per row)
        cat = pd.Categorical(values)
        names = [str(c) for c in cat.categories] + [""]  # (code -1: missing)
        lut = np.zeros(len(names), np.int64)
        for c in pd.unique(cat.codes):
            table.setdefault(names[c], min(len(table), 1))
            lut[c] = table[names[c]]
        return lut[cat.codes]
    out = np.zeros(len(values), np.int64)
    lab = pd.Series(values).fillna("").astype(str).to_numpy()
    for name in pd.unique(lab):
        if name not in table:
            table[name] = min(len(table), 1)
        out[lab == name] = table[name]
    return out



class FieldAccumulator:
    """Streaming sums for the binned fields and the non-affine MSD (memory flat in frames).

    Feed consecutive windows of tracks with :meth:`add`; every pair of detections of a
    track ``lag`` frames apart whose earlier frame lies in the window's own range is
    counted once.  Bins are fixed: ``x`` from ``x_range`` in steps of ``bins.dx d``,
    ``z`` from ``-bins.z_min d`` to ``d/2`` in steps of ``bins.dz d``.

    Sums kept: for lag 1, per (x, z) bin of the mid-point, ``n, Σu, Σu², Σw, Σw²``
    (eq. 3.1-3.2 fields; ``u = Δxs/Δt - x_drift``: xs is measured from the feed-zone edge,
    which slides along the surface at ``x_drift = v_r sin α`` as the surface rises
    vertically, while u is the material's velocity, zero in the bed); for the lags of
    :func:`lag_grid` up to ``max_lag`` frames, per species (column ``species`` when
    present) and (x, z) bin of the start point, ``n, ΣΔZ, ΣΔZ², Σζ, Σζ², ΣζΔZ`` with ζ the
    start position relative to the bin centre (§3d).  The non-affine MSD of a bin is the
    residual variance of ΔZ about its regression on ζ.  Also a histogram of the detections'
    ``zs`` per species near the surface (0.05 d bins, ``-3 d .. +1.5 d``, ``x`` in the first
    three quarters of the range) for locating z = 0 (:func:`surface_level`).

    Parameters
    ----------
    d : float
        Bead diameter, in the tracks' length unit.
    bins : Bins
        Bin sizes in diameters.
    x_range : (float, float)
        Streamwise range of the bins, length unit.
    dt : float
        Time of one frame (1 for frames, ``1/fps`` for seconds).
    max_lag : int, optional
        Longest MSD lag, frames (default :data:`MAX_LAG_FRAMES`).
    x_drift : float
        Slide of the feed-zone edge along the surface, length per time
        (:func:`heapseg.ptv.slide_rate`), subtracted from the streamwise velocity.
    """

    def __init__(self, d: float, bins: Bins, x_range, dt: float = 1.0, max_lag: int | None = None,
                 x_drift: float = 0.0):
        self.d, self.bins, self.dt = float(d), bins, float(dt)
        self.max_lag = int(MAX_LAG_FRAMES if max_lag is None else max(1, int(max_lag)))
        self.lags = lag_grid(self.max_lag)
        self.x_drift = float(x_drift) if x_drift is not None and math.isfinite(x_drift) else 0.0
        self.xe = bin_edges(float(x_range[0]), float(x_range[1]), bins.dx * d)
        self.ze = bin_edges(-bins.z_min * d, 0.5 * d, bins.dz * d)
        nx, nz = len(self.xe) - 1, len(self.ze) - 1
        self.f = np.zeros((5, nx, nz))                          # n, Su, Su2, Sw, Sw2
        self.m = np.zeros((self.lags.size, 6, 2, nx, nz))       # n, S, S2, Sz, Szz, SzS per lag, species
        self.fw = np.zeros((2, 2, nx, nz))                      # n, Sw of lag-1 pairs per species
        # n, Sr, Sr2 of the residual path (add_residual), per group of tracks (N_GROUPS)
        self.r_groups = np.zeros((N_GROUPS, self.lags.size, 3, 2, nx, nz))
        #: time unit of ``dt`` for messages ("s" with a frame rate, "frame" for frames)
        self.time_unit = "frame" if self.dt == 1.0 else "time unit of dt"
        self._wbar = None
        self.he = np.arange(-3.0, 1.5 + 1e-9, 0.05) * d         # detection-height histogram edges
        self.h = np.zeros((2, self.he.size - 1))
        self.x_hist = (float(x_range[0]), float(x_range[0]) + 0.75 * (float(x_range[1]) - float(x_range[0])))
        self._species = {}
        #: locate z = 0 on the tracked grains' top layer (surface_level); on for tracked
        #: videos (from_meta), off by default for in-memory tracks of point particles
        self.z0_from_grains = False
        self.n_disp = 0
        self.frames = [None, None]

    @classmethod
    def from_meta(cls, meta: dict, bins: Bins) -> "FieldAccumulator":
        """The accumulator of a ``heap-ptv track`` folder's ``kinematics.json`` metadata.

        Uses ``diameter, surface_L, fps, frame_step``, ``max_lag_s`` (seconds, the
        ``--max-lag`` option) and ``xs_drift`` (length per time unit, the feed-zone edge's
        slide along the surface).
        """
        step = int(meta.get("frame_step", 1) or 1)
        dt = step * (1.0 / meta["fps"] if meta.get("fps") else 1.0)
        ml = meta.get("max_lag_s")
        max_lag = None
        if ml is not None:
            if not meta.get("fps"):
                raise InputError("--max-lag is in seconds: give --fps (and --px-size) too")
            max_lag = max(2, int(round(float(ml) * float(meta["fps"]) / step)))
        acc = cls(meta["diameter"], bins, (0.0, meta["surface_L"]), dt, max_lag,
                  x_drift=float(meta.get("xs_drift") or 0.0))
        acc.time_unit = "s" if meta.get("fps") else "frame"
        acc.z0_from_grains = True
        return acc

    @property
    def r(self) -> np.ndarray:
        """``(lags, 3, 2, nx, nz)``: n, Σ, Σ² of the residual path summed over the track groups."""
        return self.r_groups.sum(axis=0)

    def _bin(self, x, z):
        ix = np.searchsorted(self.xe, x, side="right") - 1
        iz = np.searchsorted(self.ze, z, side="right") - 1
        ok = (ix >= 0) & (ix < len(self.xe) - 1) & (iz >= 0) & (iz < len(self.ze) - 1)
        return ix, iz, ok

    def _sorted(self, tracks: pd.DataFrame):
        """Rows sorted particle-major, frame-minor: ``key, frame, xs, zs, species code, particle``
        (a particle's keys at most ``max_lag`` apart never reach the next particle's)."""
        p = tracks["particle"].to_numpy(np.int64)
        f = tracks["frame"].to_numpy(np.int64)
        f0 = int(f.min())
        span = int(f.max()) - f0 + self.max_lag + 1
        key = p * span + (f - f0)
        o = np.argsort(key, kind="stable")
        sp = _species_codes(tracks["species"] if "species" in tracks.columns else None,
                            self._species)
        sp = np.zeros(len(key), np.int64) if sp is None else sp[o]
        return (key[o], f[o], tracks["xs"].to_numpy(float)[o], tracks["zs"].to_numpy(float)[o], sp, p[o])

    def add(self, tracks: pd.DataFrame, first: int | None = None, stop: int | None = None) -> None:
        """Count the pairs whose earlier frame is in ``[first, stop)`` (default: all)."""
        if len(tracks) < 2:
            return
        key, fs, x, z, sp, _ = self._sorted(tracks)
        start = np.ones(len(key), bool)
        if first is not None:
            start &= fs >= first
        if stop is not None:
            start &= fs < stop
        if start.any():
            lo, hi = int(fs[start].min()), int(fs[start].max())
            self.frames = [lo if self.frames[0] is None else min(self.frames[0], lo),
                           hi if self.frames[1] is None else max(self.frames[1], hi)]
        # detection heights near the surface (each detection once: those of this window's range)
        hx = start & (x >= self.x_hist[0]) & (x <= self.x_hist[1])
        for c in (0, 1):
            self.h[c] += np.histogram(z[hx & (sp == c)], self.he)[0]
        xe, ze = np.asarray(self.xe, float), np.asarray(self.ze, float)
        f_add = np.zeros_like(self.f)
        m_add = np.zeros_like(self.m)
        fw_add = np.zeros_like(self.fw)
        self.n_disp += _pair_sums(key, np.ascontiguousarray(x, float), np.ascontiguousarray(z, float), sp,
                                  start, xe, ze, self.dt, self.x_drift, self.lags, f_add, m_add, fw_add)
        self.f += f_add
        self.m += m_add
        self.fw += fw_add

    def species_mean_w(self, min_n: int = 10) -> np.ndarray:
        """Mean normal velocity ``w_i(x, z)`` of each species' lag-1 pairs, ``(2, nx, nz)``, pooled
        along x in :data:`X_BLOCKS` blocks
        (eq. 3.2 plus the species' segregation velocity, eq. 3.3); the mixture's where a
        species has fewer than ``min_n`` pairs in a bin, 0 where the bin is empty.  Fixed
        at the first call (after the :meth:`add` pass)."""
        if self._wbar is None:
            # pooled along x in blocks of a quarter of the range: with velocity memory a
            # bin's mean rests on few independent grains, and a grain's own velocity in
            # its bin's mean would be subtracted from its path (its spread with it)
            nx = self.f.shape[1]
            blk = np.minimum(np.arange(nx) * X_BLOCKS // max(nx, 1), X_BLOCKS - 1)

            def pooled(a):
                out = np.zeros_like(a)
                for b in range(X_BLOCKS):
                    m = blk == b
                    out[..., m, :] = a[..., m, :].sum(axis=-2, keepdims=True)
                return out

            n, sw = pooled(self.f[0]), pooled(self.f[3])
            mix = np.where(n > 0, sw / np.maximum(n, 1), 0.0)
            ns, sws = pooled(self.fw[0]), pooled(self.fw[1])
            self._wbar = np.where(ns >= min_n, sws / np.maximum(ns, 1), mix[None])
        return self._wbar

    def _flowing_bins(self, crit: float = 0.1) -> np.ndarray:
        """``(nx, nz)``: bins whose mean ``u`` is at least ``crit`` times the largest of their
        column (the flowing layer, as delta is defined, §3b)."""
        n, su = self.f[0], self.f[1]
        u = np.where(n >= 5, su / np.maximum(n, 1), 0.0)
        top = u.max(axis=1, keepdims=True)
        return (u >= crit * top) & (top > 0)

    def add_residual(self, tracks: pd.DataFrame, first: int | None = None, stop: int | None = None) -> None:
        """Second pass for D: sums of the non-affine normal path, pairs starting in ``[first, stop)``.

        Every step between consecutive detections of a track has its species' mean
        normal velocity at the step's mid-point subtracted (:meth:`species_mean_w`,
        the bin clipped into the grid), ``r = ΔZ - w_i(x, z) Δt``; the non-affine
        displacement over a lag is the sum of ``r`` along the path (§3d: the mean
        motion -- the flow of eq. 3.2 and the segregation of eq. 3.3 -- removed where
        the grain *is*, not where it started, so that the mean flow's stretching and
        the species' drift towards their side of the layer do not enter the spread).
        Sums ``n, Σ, Σ²`` per lag, species and start bin.  Call after every :meth:`add`.
        """
        if len(tracks) < 2:
            return
        wbar = self.species_mean_w()
        key, fs, x, z, sp, ps = self._sorted(tracks)
        same = np.r_[ps[1:] == ps[:-1], False]
        gap = np.r_[np.diff(fs), 0]
        nx, nz = len(self.xe) - 1, len(self.ze) - 1
        ixm = np.clip(np.searchsorted(self.xe, x + 0.5 * np.r_[np.diff(x), 0.0], side="right") - 1, 0, nx - 1)
        izm = np.clip(np.searchsorted(self.ze, z + 0.5 * np.r_[np.diff(z), 0.0], side="right") - 1, 0, nz - 1)
        resid = np.where(same, np.r_[np.diff(z), 0.0] - wbar[sp, ixm, izm] * gap * self.dt, 0.0)
        cum = np.r_[0.0, np.cumsum(resid)[:-1]]     # path before each row (differences within a track)
        # a path goes on where the grain leaves the flowing layer: ending it there would keep
        # the grains that did not go down (survivorship biases the long lags low); the start
        # bins whose mean path reaches the bed are left out instead (diffusion._alive)
        nbrk = np.zeros(len(key), np.int64)
        start = np.ones(len(key), bool)
        if first is not None:
            start &= fs >= first
        if stop is not None:
            start &= fs < stop
        r_add = np.zeros_like(self.r_groups)
        grp = np.ascontiguousarray(np.mod(ps, N_GROUPS), np.int64)
        _residual_sums(key, x, z, sp, grp, start, cum, nbrk, np.asarray(self.xe, float), np.asarray(self.ze, float),
                       self.lags, r_add)
        self.r_groups += r_add

    def field(self) -> pd.DataFrame:
        """Binned ``u, w`` with standard errors and counts (the :func:`bin_fields` columns)."""
        n, su, su2, sw, sw2 = self.f
        ix, iz = np.nonzero(n > 0)
        nn = n[ix, iz]
        out = {"x": 0.5 * (self.xe[ix] + self.xe[ix + 1]), "z": 0.5 * (self.ze[iz] + self.ze[iz + 1])}
        for name, s1, s2 in (("u", su, su2), ("w", sw, sw2)):
            mean = s1[ix, iz] / nn
            with np.errstate(invalid="ignore", divide="ignore"):
                var = np.where(nn > 1, (s2[ix, iz] - nn * mean ** 2) / (nn - 1), np.nan)
            out[name] = mean
            out[f"{name}_err"] = np.sqrt(np.maximum(var, 0) / nn)
        out["n"] = nn.astype(int)
        out["ix"], out["iz"] = ix, iz
        df = pd.DataFrame(out)
        return df[["x", "z", "u", "u_err", "w", "w_err", "n", "ix", "iz"]].sort_values(["ix", "iz"]).reset_index(drop=True)

    def _residual(self):
        """Per (lag, species, x, z) group: residual sum of squares of ΔZ about its regression
        on the start position in the bin, its degrees of freedom and the mean ΔZ."""
        n, s1, s2, sz, szz, szs = (self.m[:, i] for i in range(6))
        with np.errstate(invalid="ignore", divide="ignore"):
            nn = np.maximum(n, 1)
            sxx = szz - sz * sz / nn
            sxy = szs - sz * s1 / nn
            syy = s2 - s1 * s1 / nn
            reg = np.where(sxx > 1e-12 * self.d ** 2, sxy * sxy / np.maximum(sxx, 1e-300), 0.0)
            ss = np.maximum(syy - reg, 0.0)
            mean = s1 / nn
            var = syy / np.maximum(n - 1, 1)
        dof = np.where(n >= 4, n - 2, 0)
        return np.where(n >= 4, ss, 0.0), dof, mean, var, np.where(n >= 4, sxx, 0.0), np.where(n >= 4, sxy, 0.0)


@njit(cache=True, nogil=True)
def _bin_of(edges, v):
    """``searchsorted(edges, v, side="right") - 1`` (-1 or len(edges) - 1 when outside)."""
    return np.searchsorted(edges, v, side="right") - 1



@njit(cache=True, nogil=True)
def _seek(key, j, target):
    """The first row from ``j`` on whose key is not below ``target`` (``key`` sorted)."""
    n = key.shape[0]
    while j < n and key[j] < target:
        j += 1
    return j



@njit(cache=True, nogil=True)
def _pair_sums(key, x, z, sp, start, xe, ze, dt, x_drift, lags, f, m, fw):
    """Sums of :meth:`FieldAccumulator.add` over the pairs of one window (compiled).

    ``key`` is sorted, particle-major and frame-minor, with a particle's keys at most
    ``lags[-1]`` apart never reaching the next particle's.  For every row ``i`` with
    ``start[i]`` and every lag, the row ``j`` with ``key[j] == key[i] + lag`` (if the track
    has it) lies within the next ``lag`` rows.  Lag 1 adds ``n, Su, Su2, Sw, Sw2`` to ``f``
    at the bin of the pair's midpoint (``u = dx/dt - x_drift``); every lag adds ``n, SdZ,
    SdZ2, Sζ, Sζ², SζdZ`` to ``m[lag index, :, species]`` at the bin of the start point (ζ:
    start height above the bin centre).  Returns the number of lag-1 pairs binned.
    """
    n = key.shape[0]
    nx, nz = xe.shape[0] - 1, ze.shape[0] - 1
    nl = lags.shape[0]
    n_disp = 0
    for i in range(n):
        if not start[i]:
            continue
        ix0 = _bin_of(xe, x[i])
        iz0 = _bin_of(ze, z[i])
        inside0 = ix0 >= 0 and ix0 < nx and iz0 >= 0 and iz0 < nz
        zeta = 0.0
        if inside0:
            zeta = z[i] - 0.5 * (ze[iz0] + ze[iz0 + 1])
        s = sp[i]
        j = i + 1
        for li in range(nl):
            lag = lags[li]
            target = key[i] + lag
            j = _seek(key, j, target)
            if j >= n:
                break
            if key[j] != target:
                continue
            dx = x[j] - x[i]
            dzv = z[j] - z[i]
            if lag == 1:
                ix = _bin_of(xe, 0.5 * (x[i] + x[j]))
                iz = _bin_of(ze, 0.5 * (z[i] + z[j]))
                if ix >= 0 and ix < nx and iz >= 0 and iz < nz:
                    u = dx / dt - x_drift
                    w = dzv / dt
                    f[0, ix, iz] += 1.0
                    f[1, ix, iz] += u
                    f[2, ix, iz] += u * u
                    f[3, ix, iz] += w
                    f[4, ix, iz] += w * w
                    fw[0, s, ix, iz] += 1.0
                    fw[1, s, ix, iz] += w
                    n_disp += 1
            if inside0:
                m[li, 0, s, ix0, iz0] += 1.0
                m[li, 1, s, ix0, iz0] += dzv
                m[li, 2, s, ix0, iz0] += dzv * dzv
                m[li, 3, s, ix0, iz0] += zeta
                m[li, 4, s, ix0, iz0] += zeta * zeta
                m[li, 5, s, ix0, iz0] += zeta * dzv
    return n_disp



@njit(cache=True, nogil=True)
def _residual_sums(key, x, z, sp, grp, start, cum, nbrk, xe, ze, lags, r):
    """Sums of :meth:`FieldAccumulator.add_residual` (compiled; ``key`` sorted as in
    :func:`_pair_sums`): for every start row and lag, the path ``cum[j] - cum[i]`` added to
    ``r[track group, lag index, :, species, start bin]`` as ``n, Σ, Σ²`` unless the path left
    the flowing layer in between (``nbrk`` changed)."""
    n = key.shape[0]
    nx, nz = xe.shape[0] - 1, ze.shape[0] - 1
    nl = lags.shape[0]
    for i in range(n):
        if not start[i]:
            continue
        ix0 = _bin_of(xe, x[i])
        iz0 = _bin_of(ze, z[i])
        if not (ix0 >= 0 and ix0 < nx and iz0 >= 0 and iz0 < nz):
            continue
        s = sp[i]
        g = grp[i]
        j = i + 1
        for li in range(nl):
            target = key[i] + lags[li]
            j = _seek(key, j, target)
            if j >= n:
                break
            if key[j] != target:
                continue
            if nbrk[j] != nbrk[i]:
                break
            v = cum[j] - cum[i]
            r[g, li, 0, s, ix0, iz0] += 1.0
            r[g, li, 1, s, ix0, iz0] += v
            r[g, li, 2, s, ix0, iz0] += v * v


def _accumulate(chunks, acc: FieldAccumulator, step: int = 1, block: int = 256, on_chunk=None, add=None) -> int:
    """Feed frame-ordered track chunks to ``acc`` (``add``, default ``acc.add``) in blocks of frames; memory flat.

    Pairs up to ``acc.max_lag`` frames apart straddle blocks, so the last
    ``max_lag`` frames of a block are kept for the next.  Returns the number of tracks.
    """
    cols = ("frame", "particle", "xs", "zs", "species")  # species: per-species MSD (kinematics)
    pending = None  # the columns as arrays, frame-ordered
    ids = np.zeros(0, np.int64)
    lag = acc.max_lag
    add = acc.add if add is None else add
    cats: list = []  # categorical species: carried as codes into these categories (no strings per row)

    def column(ch, c):
        if c not in ch.columns:
            return np.zeros(len(ch), np.int8)
        v = ch[c]
        if c == "species" and isinstance(v.dtype, pd.CategoricalDtype) and (cats is not None):
            lut = np.array([cats.index(x) if x in cats else (cats.append(x) or len(cats) - 1)
                            for x in v.cat.categories] + [-1], np.int16)
            return lut[v.cat.codes.to_numpy()]
        return v.to_numpy()

    def frame_of(arrays):
        d = dict(zip(cols, arrays))
        if d["species"].dtype == np.int16:
            d["species"] = pd.Categorical.from_codes(d["species"], cats)
        return pd.DataFrame(d)

    for ch in chunks:
        if on_chunk is not None:
            on_chunk(ch)
        a = [column(ch, c) for c in cols]
        if step != 1:
            a[0] = a[0] // step
        ids = np.union1d(ids, np.unique(a[1]))  # (unique first: hashing, then a small sort)
        pending = a if pending is None else [np.concatenate([p_, a_]) for p_, a_ in zip(pending, a)]
        while len(pending[0]):
            f = pending[0]
            lo, hi = int(f[0]), int(f[-1])
            if hi - lo < block + lag:
                break
            cut, keep = np.searchsorted(f, [lo + block + lag, lo + block])
            add(frame_of([v[:cut] for v in pending]), first=lo, stop=lo + block)
            pending = [v[keep:] for v in pending]
    if pending is not None and len(pending[0]):
        add(frame_of(pending), first=int(pending[0][0]))
    return len(ids)

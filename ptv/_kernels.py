"""Numba kernels of :mod:`ptv.locate`: band pass, frame statistics, local maxima, close pairs.

Each kernel is one pass over a window that replaces several whole-array NumPy/OpenCV
operations (and their float temporaries) of the straightforward implementation
(``tests/reference/locate_reference.py``), with the same results; each is kept because
``benchmarks/bench_locate.py --kernels`` measures it clearly faster than that NumPy/OpenCV
on the same input (numbers in README.md):

- :func:`box_mean` -- ``cv2.blur`` of an integer image, bit for bit;

- :func:`band_pass` -- ``max(sign (smooth - bg), 0)`` and, in the same pass, the frame
  statistics' samples (the positive band-passed pixels on a stride-2 grid, the signed
  smoothed grey levels on a stride-4 grid, over the columns a strip owns);
- :func:`candidates`, :func:`maxima` -- pixels above the threshold equal to the maximum
  of a footprint around them (:func:`trackpy.find.grey_dilation`'s rule, as ``cv2.dilate``), one per plateau
  (of two maxima at most ``r`` apart the later in raster order is dropped), outside the
  border margin;
- :func:`refine_image` -- the image the centroids are taken on, ``max(s - dark, 0) + 1e-3``;
- :func:`collect` -- refined centroids to features (peak fallback, owned columns, appearance);
- :func:`close_pairs_keep` -- of two features closer than the separation the weaker is
  dropped (trackpy's ``where_close``), on a grid of cells instead of a k-d tree;
- :func:`sym_votes` -- the radial-symmetry votes of polarity "any" (sixteen NumPy
  ``bincount`` passes over the edge pixels), bit for bit.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from heapseg import _jitnotice

__all__ = ["box_mean", "band_pass", "candidates", "maxima", "refine_image", "collect", "close_pairs_keep",
           "com_mask", "refine_com", "sym_votes"]

_jitnotice.install()  # a cold cache (first run after install) says on stderr that it compiles


@njit(cache=True, nogil=True, inline="always")
def _reflect(i, n):
    """OpenCV's BORDER_REFLECT index (``fedcba|abcdef|fedcba``), for ``-n <= i < 2n``."""
    if i < 0:
        return -i - 1
    if i >= n:
        return 2 * n - i - 1
    return i


@njit(cache=True, nogil=True)
def box_mean(src, k, out):
    """``out[:] = cv2.blur(src.astype(float32), (k, k), borderType=cv2.BORDER_REFLECT)`` for an
    integer image (uint8, uint16) at least ``k`` pixels each way, bit for bit.

    OpenCV sums float32 pixels in double and scales once, so for integer-valued pixels the
    box mean is ``float32(S * (1 / k**2))`` of the exact integer box sum ``S``: running column
    sums (int32, vectorised), then per row a prefix sum and differences ``k`` apart.
    """
    h, w = src.shape
    r = k // 2
    scale = 1.0 / (k * k)
    wp = w + 2 * r
    vp = np.zeros(wp, np.int32)
    cs = vp[r:r + w]  # column sums over rows i - r .. i + r (reflected), in place in the padded row
    for d in range(-r, r + 1):
        row = src[_reflect(d, h)]
        for j in range(w):
            cs[j] += np.int32(row[j])
    ps = np.zeros(wp + 1, np.int32)
    for i in range(h):
        for d in range(r):
            vp[r - 1 - d] = cs[_reflect(-1 - d, w)]
            vp[w + r + d] = cs[_reflect(w + d, w)]
        c = np.int32(0)
        for j in range(wp):
            c += vp[j]
            ps[j + 1] = c
        hi = ps[k:k + w]
        o = out[i]
        for j in range(w):
            o[j] = np.float32((hi[j] - ps[j]) * scale)
        if i + 1 < h:
            add = src[_reflect(i + r + 1, h)]
            sub = src[_reflect(i - r, h)]
            for j in range(w):
                cs[j] += np.int32(add[j]) - np.int32(sub[j])


@njit(cache=True, nogil=True)
def band_pass(smooth, bg, sign, a, b, bp, pos, npos, samp, nsamp):
    """``bp[:] = max(sign * (smooth - bg), 0)`` (float32, as NumPy); returns ``(vmax, npos, nsamp)``.

    Appends to ``pos`` (from ``npos``) the positive values of ``bp[::2, a:b:2]`` and to
    ``samp`` (from ``nsamp``) the values of ``sign * smooth[::4, a:b:4]``.
    """
    h, w = smooth.shape
    s = np.float32(sign)
    z = np.float32(0.0)
    cmax = np.zeros(w, np.float32)  # column maxima: a reduction the compiler vectorises
    for i in range(h):
        for j in range(w):
            v = s * (smooth[i, j] - bg[i, j])
            v = v if v > z else z
            bp[i, j] = v
            cmax[j] = v if v > cmax[j] else cmax[j]
    for i in range(0, h, 2):
        row = bp[i, a:b]
        for j in range(0, row.size, 2):
            v = row[j]
            pos[npos] = v  # branch-free compaction of the positive values
            npos += np.int64(v > z)
    for i in range(0, h, 4):
        row = smooth[i, a:b]
        for j in range(0, row.size, 4):
            samp[nsamp] = s * row[j]
            nsamp += 1
    vmax = z
    for j in range(w):
        vmax = cmax[j] if cmax[j] > vmax else vmax
    return vmax, npos, nsamp


@njit(cache=True, nogil=True)
def candidates(bp, thr, m, cand):
    """Flat indices (raster order) into ``cand`` of the pixels ``m <= i < h - m``,
    ``m <= j < w - m`` (``m >= 1``) above ``thr`` and not below any 4-neighbour (the
    4-neighbours belong to every elliptic footprint); returns their number.

    The test runs on row views indexed from 0 (the compiler vectorises it); the
    compaction skips eight pixels at a time (candidates are rare).
    """
    h, w = bp.shape
    nc = w - 2 * m
    if nc <= 0 or m < 1:
        return 0
    nw = (nc + 7) // 8
    p = np.zeros(8 * nw, np.uint8)
    p8 = p.view(np.uint64)
    n = 0
    for i in range(m, h - m):
        c = bp[i, m:w - m]
        lft = bp[i, m - 1:w - m - 1]
        rgt = bp[i, m + 1:w - m + 1]
        up = bp[i - 1, m:w - m]
        dn = bp[i + 1, m:w - m]
        for k in range(nc):
            v = c[k]
            p[k] = (v > thr) & (v >= lft[k]) & (v >= rgt[k]) & (v >= up[k]) & (v >= dn[k])
        for q in range(nw):
            if p8[q] != 0:
                for k in range(8 * q, 8 * q + 8):
                    if p[k]:
                        cand[n] = i * w + k + m
                        n += 1
    return n


@njit(cache=True, nogil=True)
def maxima(bp, cand, ncand, margin, dy, dx, r, mark, out, always=True):
    """Local maxima of ``bp`` among the ``cand[:ncand]`` (from :func:`candidates`) into
    ``out[:n]`` (row, col; raster order); returns ``n``.

    A candidate ``(i, j)`` is a maximum when no pixel at the offsets ``(dy, dx)`` (the
    footprint, inside the image) is larger.  Of two maxima at most ``r`` apart
    (Euclidean) the later in raster order is dropped (also when the earlier one is
    itself dropped).  ``mark`` (uint8, the shape of ``bp``, zeros) is scratch, left zeroed.  Two maxima
    in each other's footprint are equal: unless ``always`` (the disc of radius ``r`` is not
    inside the footprint), the plateau search runs only for a maximum with an equal
    footprint pixel.
    """
    h, w = bp.shape
    nf = dy.size
    rf = 0  # footprint half-size
    for q in range(nf):
        rf = max(rf, abs(dy[q]), abs(dx[q]))
    r2 = r * r
    n = 0
    for t in range(ncand):
        i = cand[t] // w
        j = cand[t] - i * w
        v = bp[i, j]
        ok = True
        tie = always
        if i >= rf and i < h - rf and j >= rf and j < w - rf:  # footprint inside
            for q in range(nf):
                u = bp[i + dy[q], j + dx[q]]
                if u > v:
                    ok = False
                    break
                tie |= u == v
        else:
            for q in range(nf):
                ii = i + dy[q]
                jj = j + dx[q]
                if ii >= 0 and ii < h and jj >= 0 and jj < w:
                    u = bp[ii, jj]
                    if u > v:
                        ok = False
                        break
                    tie |= u == v
        if not ok:
            continue
        # a plateau: an earlier maximum within r drops this one (it stays marked)
        dup = False
        for ii in range(max(margin, i - r), i + 1 if tie else i - r):
            e = i - ii
            for jj in range(max(margin, j - r), min(w - margin, j + r + 1)):
                if ii == i and jj >= j:
                    break
                f = jj - j
                if mark[ii, jj] and e * e + f * f <= r2:
                    dup = True
                    break
            if dup:
                break
        mark[i, j] = 1
        if not dup:
            out[n, 0] = i
            out[n, 1] = j
            n += 1
    for t in range(ncand):  # leave mark zeroed
        mark[cand[t] // w, cand[t] % w] = 0
    return n


@njit(cache=True, nogil=True)
def refine_image(smooth, sign, dark, out):
    """``out[:] = max(sign * smooth - dark, 0) + 1e-3`` (float32, as NumPy)."""
    h, w = smooth.shape
    s = np.float32(sign)
    z = np.float32(0.0)
    eps = np.float32(1e-3)
    for i in range(h):
        for j in range(w):
            v = s * smooth[i, j] - dark
            if v < z:
                v = z
            out[i, j] = v + eps


@njit(cache=True, nogil=True)
def collect(c, rc, r0, c0, lo, hi, far, sm, out, n):
    """Append refined features of a window to ``out`` (rows x, y, mass, appearance; full-frame
    coordinates) from column ``n``; returns the new count.

    ``c``: :func:`refine_com` rows (y, x, mass) of the peaks ``rc`` (row,
    col).  A centroid farther than ``far`` from its peak pixel is put back on the peak (a dim
    bead beside bright ones pulled towards them); only features with ``lo <= x < hi`` (the
    columns the window owns) are kept; the appearance is ``sm`` at the rounded centre.
    """
    h, w = sm.shape
    for t in range(c.shape[0]):
        cy = c[t, 0]
        cx = c[t, 1]
        if not np.hypot(cx - rc[t, 1], cy - rc[t, 0]) <= far:
            cx = np.float64(rc[t, 1])
            cy = np.float64(rc[t, 0])
        x = cx + c0
        if not (x >= lo and x < hi):
            continue
        y = cy + r0
        xi = min(max(int(np.rint(x - c0)), 0), w - 1)
        yi = min(max(int(np.rint(y - r0)), 0), h - 1)
        out[0, n] = x
        out[1, n] = y
        out[2, n] = c[t, 2]
        out[3, n] = sm[yi, xi]
        n += 1
    return n


@njit(cache=True, nogil=True)
def close_pairs_keep(x, y, mass, sep):
    """Boolean keep-mask: for every pair closer than ``sep`` (``<=``), ``i < j``, drop ``j``
    if ``mass[i] >= mass[j]`` else ``i`` (:func:`scipy.spatial.cKDTree.query_pairs` order),
    on a grid of ``sep``-sized cells (each pair found once: the same cell, the cell to the
    right and the three below)."""
    n = x.size
    keep = np.ones(n, np.bool_)
    if n < 2:
        return keep
    x0 = x.min()
    y0 = y.min()
    ex = x.max() - x0
    ey = y.max() - y0
    cs = sep if sep > 0 else 1.0
    while (ex / cs + 1) * (ey / cs + 1) > 4 * n + 4096:  # cells no smaller than sep, not too many
        cs *= 2.0
    nx = int(ex / cs) + 1
    ny = int(ey / cs) + 1
    nc = nx * ny
    cell = np.empty(n, np.int32)
    head = np.zeros(nc + 1, np.int32)
    for i in range(n):
        c = int((y[i] - y0) / cs) * nx + int((x[i] - x0) / cs)
        cell[i] = c
        head[c + 1] += 1
    for c in range(nc):
        head[c + 1] += head[c]
    order = np.empty(n, np.int32)
    fill = head[:nc].copy()
    for i in range(n):
        order[fill[cell[i]]] = i
        fill[cell[i]] += 1
    s2 = sep * sep
    for i in range(n):
        ci = cell[i]
        cy = ci // nx
        cx = ci - cy * nx
        xi = x[i]
        yi = y[i]
        # each unordered pair once: this cell (later entries), the right cell, the three below
        for g in range(5):
            if g == 0:
                gx, gy = cx, cy
            elif g == 1:
                gx, gy = cx + 1, cy
            else:
                gx, gy = cx + g - 3, cy + 1
            if gx < 0 or gx >= nx or gy >= ny:
                continue
            c = gy * nx + gx
            t0 = head[c]
            for t in range(t0, head[c + 1]):
                j = order[t]
                if g == 0 and j <= i:
                    continue
                dx = xi - x[j]
                dy = yi - y[j]
                if dx * dx + dy * dy <= s2:
                    lo_, hi_ = (i, j) if i < j else (j, i)
                    if mass[lo_] >= mass[hi_]:
                        keep[hi_] = False
                    else:
                        keep[lo_] = False
    return keep


def com_mask(radius: int):
    """The ``(dy, dx)`` offsets (int16, from the window's corner) of the centroid disc of
    ``radius``: :func:`trackpy.masks.binary_mask` (``(y/r)^2 + (x/r)^2 <= 1``), raster order."""
    p = np.arange(-radius, radius + 1)
    yy, xx = np.meshgrid(p, p, indexing="ij")
    m = (yy / radius) ** 2 + (xx / radius) ** 2 <= 1
    my, mx = np.nonzero(m)
    return my.astype(np.int16), mx.astype(np.int16)


@njit(cache=True, nogil=True)
def refine_com(image, radius, coords, max_iterations, shift_thresh, mask_y, mask_x, out):
    """Centroids (rows y, x, mass into ``out``, float64) of the features at the integer
    ``coords`` (rows y, x) over the disc :func:`com_mask` of ``radius``.

    The same arithmetic, in the same order and types, as trackpy's numba
    ``_numba_refine_2D`` (:func:`trackpy.refine.refine_com_arr` with ``characterize=False``):
    the centre of mass of the disc; while it is ``shift_thresh`` or more off the disc's
    centre the disc moves one pixel that way (at most ``max_iterations`` discs, never
    outside the image).  Unlike trackpy's it is cached on disk, not compiled in every process.
    """
    shape_y, shape_x = image.shape
    upper_y = shape_y - radius - 1
    upper_x = shape_x - radius - 1
    n_mask = mask_y.shape[0]
    for feat in range(coords.shape[0]):
        cy = coords[feat, 0]
        cx = coords[feat, 1]
        cm_iy = 0.0
        cm_ix = 0.0
        mass = 0.0
        for _it in range(max_iterations):
            cm_ny = 0.0
            cm_nx = 0.0
            sq_y = cy - radius
            sq_x = cx - radius
            mass = 0.0
            for i in range(n_mask):
                px = image[sq_y + mask_y[i], sq_x + mask_x[i]]
                cm_ny += px * mask_y[i]
                cm_nx += px * mask_x[i]
                mass += px
            cm_ny /= mass
            cm_nx /= mass
            cm_iy = cm_ny - radius + cy
            cm_ix = cm_nx - radius + cx
            off_y = cm_ny - radius
            off_x = cm_nx - radius
            if abs(off_y) < shift_thresh and abs(off_x) < shift_thresh:
                break
            if off_y > shift_thresh:
                cy += 1
            elif off_y < -shift_thresh:
                cy -= 1
            if off_x > shift_thresh:
                cx += 1
            elif off_x < -shift_thresh:
                cx -= 1
            if cy < radius:
                cy = radius
            if cx < radius:
                cx = radius
            if cy > upper_y:
                cy = upper_y
            if cx > upper_x:
                cx = upper_x
        out[feat, 0] = cm_iy
        out[feat, 1] = cm_ix
        out[feat, 2] = mass


@njit(cache=True, nogil=True)
def sym_votes(gx, gy, mag, thr, sat_div, steps):
    """The vote sums of ``ptv.locate``'s radial-symmetry map, flat ``(h * w,)`` float64, bit
    for bit as the NumPy code of ``tests/reference/locate_reference.py`` (``_ref_sym_votes``).

    Every edge pixel (``mag > thr``, raster order) votes at ``steps[t] * (gx, gy) / mag``
    from itself for each step (float32, the products NumPy forms), splatted bilinearly with
    weight ``min(1, mag / sat_div)``.  NumPy adds one ``bincount`` per step and corner to
    the sums; here each corner's votes of a step are summed in pixel order in a scratch row
    (a ``bincount``), and the four rows are added to the sums in corner order, bin by bin:
    the same float64 additions in the same order.
    """
    h, w = mag.shape
    n = 0
    for i in range(h):
        for j in range(w):
            if mag[i, j] > thr:
                n += 1
    ys = np.empty(n, np.int64)
    xs = np.empty(n, np.int64)
    ux = np.empty(n, np.float32)
    uy = np.empty(n, np.float32)
    sat = np.empty(n, np.float32)
    one = np.float32(1.0)
    k = 0
    for i in range(h):
        for j in range(w):
            m = mag[i, j]
            if m > thr:
                ys[k] = i
                xs[k] = j
                ux[k] = gx[i, j] / m
                uy[k] = gy[i, j] / m
                q = m / sat_div
                sat[k] = one if q > one else q
                k += 1
    hw = h * w
    acc = np.zeros(hw)
    part = np.zeros((4, hw))  # corners (0, 0), (1, 0), (0, 1), (1, 1): NumPy's order
    for t in range(steps.size):
        c = steps[t]
        for k in range(n):
            px = np.float64(xs[k]) + np.float64(c * ux[k])
            py = np.float64(ys[k]) + np.float64(c * uy[k])
            if not (np.isfinite(px) and np.isfinite(py)):
                continue  # (NumPy's integer cast of NaN lands outside the frame: no vote)
            fx0 = np.floor(px)
            fy0 = np.floor(py)
            x0 = int(fx0)
            y0 = int(fy0)
            fx = px - fx0
            fy = py - fy0
            s = np.float64(sat[k])
            in0 = 0 <= x0 < w
            in1 = 0 <= x0 + 1 < w
            if 0 <= y0 < h:
                b = y0 * w + x0
                if in0:
                    part[0, b] += ((1 - fx) * (1 - fy)) * s
                if in1:
                    part[1, b + 1] += (fx * (1 - fy)) * s
            if 0 <= y0 + 1 < h:
                b = (y0 + 1) * w + x0
                if in0:
                    part[2, b] += ((1 - fx) * fy) * s
                if in1:
                    part[3, b + 1] += (fx * fy) * s
        for j in range(hw):
            a = acc[j]
            for corner in range(4):
                a += part[corner, j]
                part[corner, j] = 0.0
            acc[j] = a
    return acc

"""A tiny disc-bed renderer with exact truth, for the imaging tests.

Independent of the ``synthetic`` package (a second, simpler renderer, so imaging is not only
tested on images made by one renderer): a
dense, jittered hexagonal packing of discs below a straight free surface,
heavy (dark, with a specular spot) or light (bright) with probability given by
a light-fraction function of x_norm, drawn 4x supersampled with
``cv2.circle`` and reduced with ``INTER_AREA`` (anti-aliased edges), then
multiplied by an illumination gradient and given camera noise.  The truth is
the realised light fraction of the drawn particle area in each x_norm bin of
the box, counted on the supersampled label map.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from heapseg.geometry import Surface

__all__ = ["render_bed", "box_truth"]

SS = 4  # supersampling


def render_bed(c_light, *, shape=(240, 480), surface=(40.0, 50.0, 440.0, 190.0), d=9.0, spread=0.1,
               grey_heavy=45.0, grey_light=205.0, grey_bg=110.0, gradient=0.15, noise=2.0,
               bit16=False, alternate=False, seed=0):
    """Render a bed; return ``(image, labels)``.

    Parameters
    ----------
    c_light : callable or float
        Light fraction as a function of x_norm along the surface extent (or a constant).
    shape : (rows, cols)
    surface : (x0, y0, x1, y1)
        The free surface; discs fill the image below it, continued upstream to
        the image edge, and end at a wall at x1 (empty beyond it).
    d : float
        Mean disc diameter, pixels; ``spread`` the relative uniform spread (±).
    gradient : float
        Relative illumination change across the image, left (1 - g/2) to right (1 + g/2).
    noise : float
        Camera noise sigma in 8-bit grey levels.
    bit16 : bool
        Return uint16 (the 8-bit picture scaled by 257) instead of uint8.
    alternate : bool
        Ignore ``c_light`` and alternate the species bead by bead along each
        lattice row (an exactly 50:50 bed in every bin, without sampling scatter).

    Returns
    -------
    image : ndarray uint8 or uint16
    labels : ndarray uint8, supersampled (rows*4, cols*4): 0 empty, 1 heavy, 2 light
    """
    rng = np.random.default_rng(seed)
    rows, cols = shape
    s = Surface(*surface)
    cfun = c_light if callable(c_light) else (lambda x, v=float(c_light): np.full_like(np.asarray(x, float), v))
    lab = np.zeros((rows * SS, cols * SS), np.uint8)
    shade = np.zeros((rows * SS, cols * SS), np.float32)
    a = d * 1.0
    hgt = a * math.sqrt(3) / 2
    ys = np.arange(-d, rows + d, hgt)
    for i, yc in enumerate(ys):
        xs = np.arange(-d, cols + d, a) + (a / 2 if i % 2 else 0)
        for jj, xc in enumerate(xs):
            x = xc + rng.uniform(-0.08, 0.08) * d
            y = yc + rng.uniform(-0.08, 0.08) * d
            if x > s.x1 - 0.5 * d or y < float(s.y_at(x)) + 0.5 * d:
                continue
            dia = d * (1 + rng.uniform(-spread, spread)) * 0.97
            xn = (x - s.x0) / (s.x1 - s.x0)
            light = rng.random() < float(np.clip(cfun(np.clip(xn, 0, 1)), 0, 1))
            if alternate:
                light = (jj + i // 2) % 2 == 0
            c = (int(round((x + 0.5) * SS - 0.5)), int(round((y + 0.5) * SS - 0.5)))
            r = int(round(dia / 2 * SS))
            cv2.circle(lab, c, r, 2 if light else 1, -1, lineType=cv2.LINE_8)
            if light:
                cv2.circle(shade, c, r, grey_light, -1, lineType=cv2.LINE_8)
            else:
                cv2.circle(shade, c, r, grey_heavy, -1, lineType=cv2.LINE_8)
                hc = (c[0] - r // 3, c[1] - r // 3)
                cv2.circle(shade, hc, max(1, r // 5), 235.0, -1, lineType=cv2.LINE_8)
    shade[lab == 0] = grey_bg
    img = cv2.resize(shade, (cols, rows), interpolation=cv2.INTER_AREA).astype(np.float64)
    xx = np.arange(cols)[None, :] / max(cols - 1, 1)
    img *= 1 + gradient * (xx - 0.5)
    if noise > 0:
        img += rng.normal(0, noise, img.shape)
    img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    if bit16:
        img = img.astype(np.uint16) * 257
    return img, lab


def box_truth(labels, box, edges):
    """Realised light fraction of particle area per x_norm bin of a vertical-sided box.

    Counted on the supersampled label map: a supersample belongs to the box when
    its centre lies inside, to a bin by its column's x_norm.
    """
    box = np.asarray(box, float)
    rows, cols = labels.shape
    xs = (np.arange(cols) + 0.5) / SS - 0.5
    ys = (np.arange(rows) + 0.5) / SS - 0.5
    xa, xb = box[0, 0], box[1, 0]
    h = box[3, 1] - box[0, 1]
    m = (box[1, 1] - box[0, 1]) / (xb - xa)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        xl, xh = xa + lo * (xb - xa), xa + hi * (xb - xa)
        cs = np.nonzero((xs >= xl) & (xs < xh))[0]
        light = heavy = 0
        for j in cs:
            ytop = box[0, 1] + m * (xs[j] - xa)
            r = np.nonzero((ys >= ytop) & (ys < ytop + h))[0]
            col = labels[r, j]
            light += int(np.count_nonzero(col == 2))
            heavy += int(np.count_nonzero(col == 1))
        out.append(light / max(light + heavy, 1))
    return np.array(out)

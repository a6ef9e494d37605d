"""Deposit stills: a segregated heap bed with a known light-particle profile c_l(x).

The scene (paper §2b, Figure 2a): a free surface inclined at the repose angle
from the feed-zone edge (upstream, streamwise x = 0) to the wall (x = L), a
flowing layer of depth ``delta`` under it and the fixed bed below.  Above the
surface is the dark backdrop behind the front glass; right of the wall, the
wall (also backdrop).

Why columns carry the profile: during steady filling every column of the bed
holds material deposited at one streamwise position (the surface rises
vertically while its ends stay in the same columns, ``docs/conventions.md``),
so a bead whose centre is in image column ``col`` is light with probability
``c_l(x_norm)``, ``x_norm = (col - x0) / (x1 - x0)`` (= x / L).  Beads of the
flowing layer are drawn mixed, light with probability ``layer_c`` (the inlet
``c0``), or with the bed profile when ``layer_c`` is None.

The beads are one dense packing (:func:`synthetic.packing.pack_discs`, rows
parallel to the surface) and the two reference images -- pure heavy and pure
light beds -- use the *same* bead positions and sizes and the same
illumination, with independent camera noise: they differ from the deposit
only in the species, as a calibration with the real pure beds intends.

Truth (:meth:`Deposit.truth`, the ``deposit`` section of ``truth.json``):
the exact box (``heapseg.geometry.box_below_surface``), the bins, the light
fraction *realised* in each bin -- counted from the beads actually drawn whose
centres lie inside the box and the bin -- its disc-area-weighted version, the
requested profile at the bin centres, and the counts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from heapseg.errors import InputError, check_fraction, check_nonnegative, check_positive
from heapseg.geometry import Surface, box_below_surface, box_x_norm

from .packing import pack_discs
from .render import MATERIALS, RenderStyle, check_shape, optics_truth, render_frame

__all__ = ["DepositScene", "Deposit", "make_deposit", "as_profile", "logistic_profile", "model_profile",
           "default_surface", "realised_fraction"]


def default_surface(shape=(540, 1000), alpha_deg: float = 20.0, margin: float = 40.0, top: float = 45.0):
    """Default free surface of a deposit still: from ``(margin, top)`` at ``alpha_deg`` to ``width - margin``.

    Parameters
    ----------
    shape : (int, int)
        ``(height, width)`` of the image, pixels.
    alpha_deg : float
        Repose angle, degrees.
    margin : float
        Columns left free at each side, pixels.
    top : float
        Row of the upstream end, pixels.

    Returns
    -------
    (x0, y0, x1, y1) : tuple of float
        Upstream and downstream points, image pixels (y down).

    Examples
    --------
    >>> [round(v, 3) for v in default_surface((540, 1000), alpha_deg=45.0)]
    [40.0, 45.0, 960.0, 965.0]
    """
    h, w = shape
    x0, x1 = float(margin), float(w - margin)
    return (x0, float(top), x1, float(top) + (x1 - x0) * math.tan(math.radians(alpha_deg)))


# --- the light-concentration profile -----------------------------------------------

def logistic_profile(x_mid: float = 0.5, width: float = 0.1):
    """An analytic stand-in for a segregated deposit, ``c_l(x) = 1 / (1 + exp(-(x - x_mid)/width))``.

    Heavy-rich upstream, light-rich at the wall, as in the paper's Figure 10;
    with ``x_mid = 0.5`` it conserves the 50:50 inlet mass, ∫ c_l dx = 0.5 (§4).

    Parameters
    ----------
    x_mid : float
        x/L where c_l = 1/2.
    width : float
        Width of the transition, in x/L (> 0).

    Returns
    -------
    profile : callable
        ``profile(x_norm) -> c_l`` (vectorised), with a ``description`` attribute.

    Examples
    --------
    >>> prof = logistic_profile(0.5, 0.1)
    >>> [round(float(v), 4) for v in prof([0.0, 0.5, 1.0])]
    [0.0067, 0.5, 0.9933]
    """
    x_mid, width = float(x_mid), check_positive(width, "width")

    def profile(x):
        return 1.0 / (1.0 + np.exp(-(np.asarray(x, dtype=float) - x_mid) / width))
    profile.description = f"logistic(x_mid={x_mid:g}, width={width:g})"
    return profile


def _interp_profile(x, c, what):
    x = np.asarray(x, dtype=float).ravel()
    c = np.asarray(c, dtype=float).ravel()
    if x.size != c.size or x.size < 2:
        raise InputError(f"{what}: needs at least two (x_norm, c_light) points of equal length")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(c))):
        raise InputError(f"{what}: x_norm and c_light must be finite")
    if np.any(np.diff(x) <= 0):
        order = np.argsort(x, kind="stable")
        x, c = x[order], c[order]
        if np.any(np.diff(x) <= 0):
            raise InputError(f"{what}: x_norm values must be distinct")
    if c.min() < -1e-9 or c.max() > 1 + 1e-9:
        raise InputError(f"{what}: c_light must lie in [0, 1], got {c.min():g}..{c.max():g}")
    c = np.clip(c, 0.0, 1.0)

    def profile(xq):
        return np.interp(np.asarray(xq, dtype=float), x, c)
    profile.description = what
    return profile


def model_profile(pe: float = 189.0, lam: float = 0.21, c0: float = 0.5):
    """The deposit predicted by ``model.solve(pe, lam, c0)`` (paper §4; glass–steel default).

    Parameters
    ----------
    pe : float
        Peclet number.
    lam : float
        Segregation number Lambda.
    c0 : float
        Inlet light concentration.

    Returns
    -------
    profile : callable
        ``profile(x_norm) -> c_l``, the model deposit c(x, -1) interpolated linearly.
    """
    try:
        from heapseg import model  # lazy: the model loads numba, needed only for a model profile
        solve = getattr(model, "solve", None)
        if solve is None:
            from heapseg.model.solver import solve
    except ImportError as exc:  # pragma: no cover - model is part of the project
        raise InputError(f"the model package is not available: {exc}") from None
    sol = solve(pe, lam, c0)
    prof = as_profile(sol)
    prof.description = f"model.solve(pe={pe:g}, lam={lam:g}, c0={c0:g})"
    return prof


def as_profile(spec):
    """Turn a profile specification into a function ``c_l(x_norm)``.

    Parameters
    ----------
    spec : callable, float, str or Path, (x, c) pair, or object with ``.x`` and ``.deposit``
        A function of ``x_norm`` (vectorised); a constant; a CSV with columns
        ``x_norm,c_light`` (as written by ``heap-imaging profile`` or
        ``heap-model``); a pair of arrays; or a ``model.solve`` Solution.
        Tables are interpolated linearly and held constant beyond their ends.

    Returns
    -------
    profile : callable
        ``profile(x_norm) -> c_l`` in [0, 1] (vectorised), with a ``description``
        attribute; None gives :func:`logistic_profile`.

    Raises
    ------
    heapseg.errors.InputError
        For a specification that is not one of these, or values outside [0, 1].

    Examples
    --------
    >>> prof = as_profile(([0.0, 1.0], [0.2, 0.8]))
    >>> [round(float(v), 6) for v in prof([0.0, 0.5, 2.0])]
    [0.2, 0.5, 0.8]
    """
    if spec is None:
        return logistic_profile()
    if hasattr(spec, "x") and hasattr(spec, "deposit"):
        return _interp_profile(spec.x, spec.deposit, "model deposit")
    if isinstance(spec, (str, Path)):
        return _csv_profile(Path(spec))
    if callable(spec):
        def profile(x, _f=spec):
            x = np.asarray(x, dtype=float)
            try:
                c = np.broadcast_to(np.asarray(_f(x), dtype=float), x.shape)
            except Exception as exc:  # noqa: BLE001 -- user callable
                raise InputError(f"profile function failed on an array of x_norm: {exc}") from None
            if not np.all(np.isfinite(c)) or c.min() < -1e-9 or c.max() > 1 + 1e-9:
                raise InputError("profile function must return c_light in [0, 1]")
            return np.clip(c, 0.0, 1.0)
        profile.description = getattr(spec, "description", getattr(spec, "__name__", "function"))
        return profile
    if isinstance(spec, (int, float, np.floating)) and not isinstance(spec, bool):
        c = check_fraction(spec, "c_light")

        def profile(x):
            return np.full(np.shape(x), c)
        profile.description = f"constant({c:g})"
        return profile
    if isinstance(spec, (tuple, list)) and len(spec) == 2:
        return _interp_profile(spec[0], spec[1], "profile table")
    raise InputError(f"cannot use {type(spec).__name__} as a c_light profile "
                     "(give a function, a number, a CSV, an (x, c) pair or a model Solution)")


def _csv_profile(path: Path):
    import pandas as pd  # lazy: pandas (~0.3 s of heap-synth's start-up) only for a CSV profile

    if not path.is_file():
        raise InputError(f"profile CSV not found: {path}")
    try:
        df = pd.read_csv(path)
    except Exception as exc:  # noqa: BLE001
        raise InputError(f"profile CSV {path}: cannot read ({exc})") from None
    cols = {c.strip().lower(): c for c in df.columns}
    xc = cols.get("x_norm") or cols.get("x")
    cc = cols.get("c_light") or cols.get("deposit")
    if xc is None or cc is None:
        raise InputError(f"profile CSV {path}: needs columns x_norm and c_light, got {list(df.columns)}")
    return _interp_profile(df[xc].to_numpy(float), df[cc].to_numpy(float), f"csv {path.name}")


# --- the scene -------------------------------------------------------------------------

@dataclass(frozen=True)
class DepositScene:
    """Geometry, beads and camera of a deposit still (pixels unless stated).

    Parameters
    ----------
    shape : (int, int)
        ``(height, width)`` of the image.
    surface : (x0, y0, x1, y1)
        Free surface, upstream (feed-zone edge) first, downstream end (wall) second.
    diameter_px : float
        Mean bead diameter.
    size_spread : float
        Relative half-width of the uniform diameter distribution (0.10 = the paper's ±10 %).
    delta_px : float
        Flowing-layer depth δ, measured normal to the surface.
    layer_c : float or None
        Light fraction of the flowing layer (mixed at the inlet value c0);
        None draws the bed profile up to the surface.
    box_below, box_height : float, optional
        Vertical distance from the surface to the box top, and box height;
        default ``delta_px / cos(alpha) + d/2`` (just below the flowing layer) and ``6 d``.
    box_columns : (float, float), optional
        Image columns of the box sides; default the surface ends (x0, x1).
    n_bins : int
        Streamwise bins of the truth over the box.
    px_size : float
        Metres per pixel (metadata; 3e-4 makes d = 10 px a 3 mm bead).
    fps : float
        Frame rate, 1/s (metadata, shared with a video of the same set-up).
    heavy_material, light_material : str
        Bead looks, see :data:`synthetic.render.MATERIALS`.
    style : RenderStyle, optional
        Camera and lighting; default ``RenderStyle.experiment()``.
    seed : int
        Seed of the packing, the species draw and the camera noise.
    sampling : {"random", "stratified"}
        How bed beads get their species.  ``"random"``: each bead independently
        light with probability c_l(x) (binomial scatter, sd sqrt(c(1-c)/n) per bin
        of n beads).  ``"stratified"``: the beads of the analysed box (and,
        separately, the rest) taken in groups of 4 consecutive in x; each group holds the expected number of light beads (rounded so
        that the running total never drifts), placed at random within the group;
        the realised fraction of any streamwise interval then matches c_l(x)
        to about one bead, which isolates measurement error from sampling noise.
    """

    shape: tuple = (540, 1000)
    surface: tuple = field(default_factory=default_surface)
    diameter_px: float = 10.0
    size_spread: float = 0.10
    delta_px: float = 60.0
    layer_c: float | None = 0.5
    box_below: float | None = None
    box_height: float | None = None
    box_columns: tuple | None = None
    n_bins: int = 20
    px_size: float = 3.0e-4
    fps: float = 400.0
    heavy_material: str = "steel"
    light_material: str = "ceramic"
    style: RenderStyle | None = None
    seed: int = 0
    sampling: str = "random"

    def __post_init__(self):
        h, w = check_shape(self.shape, minimum=16)
        object.__setattr__(self, "shape", (h, w))
        object.__setattr__(self, "surface", tuple(float(v) for v in np.asarray(self.surface, float).ravel()))
        surf = Surface.from_points(self.surface)
        if not 0.0 < surf.alpha_deg < 60.0:
            raise InputError(f"surface: the repose angle must be in (0, 60) degrees, got {surf.alpha_deg:.2f}")
        d = check_positive(self.diameter_px, "diameter_px")
        if not 0.0 <= self.size_spread < 0.5:
            raise InputError(f"size_spread must be in [0, 0.5), got {self.size_spread!r}")
        check_nonnegative(self.delta_px, "delta_px")
        if self.layer_c is not None:
            check_fraction(self.layer_c, "layer_c")
        if int(self.n_bins) != self.n_bins or self.n_bins < 1:
            raise InputError(f"n_bins must be a positive integer, got {self.n_bins!r}")
        check_positive(self.px_size, "px_size")
        check_positive(self.fps, "fps")
        mats = (self.style.materials if self.style is not None else MATERIALS)
        for name in ("heavy_material", "light_material"):
            if getattr(self, name) not in mats:
                raise InputError(f"{name} must be one of {sorted(mats)}, got {getattr(self, name)!r}")
        if self.style is not None and not isinstance(self.style, RenderStyle):
            raise InputError("style must be a synthetic.render.RenderStyle")
        if d > 0.2 * min(h, w):
            raise InputError(f"diameter_px {d:g} is too large for a {w}x{h} image")
        box = self.box
        if box[:, 0].min() < 0 or box[:, 0].max() > w - 1 or box[:, 1].min() < 0 or box[:, 1].max() > h - 1:
            raise InputError(f"the deposit box {np.round(box, 1).tolist()} is outside the {w}x{h} image; "
                             "lower the surface, shorten --box-below/--box-height or enlarge the image")

    @property
    def surf(self) -> Surface:
        return Surface.from_points(self.surface)

    @property
    def box(self) -> np.ndarray:
        """Box corners (4, 2): upstream-top, downstream-top, downstream-bottom, upstream-bottom."""
        surf = self.surf
        below = self.box_below
        if below is None:
            below = self.delta_px / math.cos(surf.alpha) + 0.5 * self.diameter_px
        height = 6.0 * self.diameter_px if self.box_height is None else self.box_height
        return box_below_surface(surf, float(below), float(height), self.box_columns)

    @property
    def render_style(self) -> RenderStyle:
        return self.style if self.style is not None else RenderStyle.experiment()

    @property
    def bin_edges(self) -> np.ndarray:
        return np.linspace(0.0, 1.0, int(self.n_bins) + 1)


@dataclass(frozen=True)
class Deposit:
    """A rendered deposit, its references, the beads and the truth.

    Parameters
    ----------
    scene : DepositScene
        The scene rendered.
    image, heavy_ref, light_ref : numpy.ndarray
        uint8/uint16 images of the deposit and of pure heavy / pure light beds.
    x, y, diameter : numpy.ndarray
        Bead centres and diameters, pixels.
    light : numpy.ndarray of bool
        Species drawn (True = light).
    flowing : numpy.ndarray of bool
        Bead belongs to the flowing layer (zs > -delta), not the bed.
    truth : dict
        The ``deposit`` section of ``truth.json``.
    """

    scene: DepositScene
    image: np.ndarray
    heavy_ref: np.ndarray
    light_ref: np.ndarray
    x: np.ndarray
    y: np.ndarray
    diameter: np.ndarray
    light: np.ndarray
    flowing: np.ndarray
    truth: dict


def _in_box(box, x, y):
    xa, xb = box[0, 0], box[1, 0]
    f = (x - xa) / (xb - xa)
    top = box[0, 1] + f * (box[1, 1] - box[0, 1])
    bot = box[3, 1] + f * (box[2, 1] - box[3, 1])
    return (f >= 0) & (f <= 1) & (y >= top) & (y <= bot), f


def realised_fraction(box, bin_edges, x, y, diameter, light):
    """Light fraction per bin of the beads whose centres lie in the box.

    Parameters
    ----------
    box : array_like, shape (4, 2)
        Box corners (:func:`heapseg.geometry.box_below_surface`).
    bin_edges : array_like
        Bin edges in x_norm across the box.
    x, y : array_like
        Bead centres, pixels.
    diameter : array_like
        Bead diameters, pixels (weights of the area fraction, d²).
    light : array_like of bool
        True for light beads.

    Returns
    -------
    count_fraction : ndarray
        Light beads / beads per bin (NaN where a bin is empty).
    area_fraction : ndarray
        Light disc area / disc area per bin (NaN where empty).
    n : ndarray of int
        Beads per bin.
    n_light : ndarray of int
        Light beads per bin.
    """
    inside, f = _in_box(np.asarray(box, float), np.asarray(x, float), np.asarray(y, float))
    nb = len(bin_edges) - 1
    k = np.clip(np.searchsorted(bin_edges, f[inside], side="right") - 1, 0, nb - 1)
    lt = np.asarray(light, bool)[inside]
    a = np.asarray(diameter, float)[inside] ** 2
    n = np.bincount(k, minlength=nb)
    n_l = np.bincount(k, weights=lt.astype(float), minlength=nb)
    a_all = np.bincount(k, weights=a, minlength=nb)
    a_l = np.bincount(k, weights=a * lt, minlength=nb)
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(n > 0, n_l / np.maximum(n, 1), np.nan)
        afrac = np.where(a_all > 0, a_l / np.where(a_all > 0, a_all, 1.0), np.nan)
    return frac, afrac, n, n_l.astype(int)


def stratified_species(p, key, rng, group: int = 4) -> np.ndarray:
    """Light/heavy draw with the expected light count in every group of ``group`` beads.

    Beads are ordered by ``key`` (the image column) and cut into consecutive
    groups; group g gets ``n_g`` light beads with ``sum_{h<=g} n_h`` the running
    sum of ``p`` rounded systematically (random offset), so counts never drift
    by more than one bead, and its light beads are drawn within the group
    with probability proportional to ``p`` (Gumbel top-k).
    """
    p = np.clip(np.asarray(p, dtype=float), 0.0, 1.0)
    order = np.argsort(np.asarray(key, dtype=float), kind="stable")
    grp = np.arange(p.size) // group
    sums = np.bincount(grp, weights=p[order])
    edges = np.floor(np.concatenate([[0.0], np.cumsum(sums)]) + rng.random())
    n_light = np.diff(edges).astype(int)
    with np.errstate(divide="ignore"):
        score = np.log(p[order]) - np.log(-np.log(rng.random(p.size)))  # Gumbel top-k
    # rank within each group by descending score
    idx = np.lexsort((-score, grp))
    rank = np.empty(p.size, dtype=int)
    starts = np.searchsorted(grp[idx], grp[idx])
    rank[idx] = np.arange(p.size) - starts
    light_sorted = (rank < n_light[grp]) & (p[order] > 0)
    light = np.empty(p.size, dtype=bool)
    light[order] = light_sorted
    return light


def _pack_heap(scene: DepositScene, surf: Surface, d: float, seed: int):
    """One dense packing for the whole heap, rows parallel to the surface (Figure 2a).

    The beads' tops touch the surface (centres at zs <= -d/2), none lies beyond the wall."""
    h, w = scene.shape
    margin = 1.5 * d
    x_max = min(surf.x1 - 0.5 * d, w - 1 + margin)

    def region(x, y):
        _, zs = surf.to_surface(x, y)
        return zs <= -0.5 * d

    y_top = max(float(min(surf.y_at(-margin), surf.y_at(x_max))) - margin, -margin)  # highest surface point
    return pack_discs((-margin, y_top, x_max, h - 1 + margin),
                      d, scene.size_spread, rng=np.random.default_rng([seed, 0]), angle_deg=surf.alpha_deg,
                      mask=region)


def _draw_species(scene: DepositScene, x, y, p_light, flowing, seed: int) -> np.ndarray:
    """Which beads are light (True): ``scene.sampling`` draws with probabilities ``p_light``."""
    rng_species = np.random.default_rng([seed, 1])
    if scene.sampling == "stratified":
        # stratify the beads in the analysed box and those outside it separately, so
        # that every streamwise interval of the box holds its expected light count
        in_box, _ = _in_box(scene.box, x, y)
        light = np.zeros(x.size, dtype=bool)
        for sel in (in_box, ~in_box):
            light[sel] = stratified_species(p_light[sel], x[sel], rng_species)
        if scene.layer_c is not None:  # the flowing layer stays an independent mixture
            light = np.where(flowing, rng_species.random(x.size) < p_light, light)
    elif scene.sampling == "random":
        light = rng_species.random(x.size) < p_light
    else:
        raise InputError(f"sampling must be 'random' or 'stratified', got {scene.sampling!r}")
    return light


def _deposit_truth(scene: DepositScene, prof, surf: Surface, style: RenderStyle, x, y, diam, light,
                   p_light) -> dict:
    """The ``deposit`` section of ``truth.json``: the box, the bins and the realised light fraction."""
    h, w = scene.shape
    d = float(scene.diameter_px)
    seed = int(scene.seed)
    box = scene.box
    edges = scene.bin_edges
    centres = 0.5 * (edges[:-1] + edges[1:])
    frac, afrac, n, n_l = realised_fraction(box, edges, x, y, diam, light)
    # the streamwise x/L of each bin centre (equal to x_norm when the box spans the surface)
    col_c = box[0, 0] + centres * (box[1, 0] - box[0, 0])
    target = prof(np.clip((col_c - surf.x0) / (surf.x1 - surf.x0), 0.0, 1.0))
    inside, _ = _in_box(box, x, y)
    expected = np.full(len(centres), np.nan)
    k = np.clip(np.searchsorted(edges, box_x_norm(box, x[inside]), side="right") - 1, 0, len(centres) - 1)
    sums = np.bincount(k, weights=p_light[inside], minlength=len(centres))
    expected[n > 0] = sums[n > 0] / n[n > 0]
    truth = {
        "units": "px",
        "shape": [h, w],
        "box": box.tolist(),
        "surface": surf.points,
        "alpha_deg": surf.alpha_deg,
        "L_px": surf.length,
        "px_size": float(scene.px_size),
        "diameter_px": d,
        "size_spread": float(scene.size_spread),
        "delta_px": float(scene.delta_px),
        "layer_c": None if scene.layer_c is None else float(scene.layer_c),
        "heavy_material": scene.heavy_material,
        "light_material": scene.light_material,
        "bit_depth": int(style.bit_depth),
        "seed": seed,
        "sampling": scene.sampling,
        "profile": getattr(prof, "description", "function"),
        "optics": optics_truth(style, scene.heavy_material, scene.light_material, d),
        "bin_edges": edges.tolist(),
        "bin_centres": centres.tolist(),
        "light_fraction": frac.tolist(),
        "light_fraction_area": afrac.tolist(),
        "light_fraction_expected": expected.tolist(),
        "target": target.tolist(),
        "n_particles": n.tolist(),
        "n_light": n_l.tolist(),
        "n_particles_total": int(x.size),
        "n_particles_box": int(inside.sum()),
        "definitions": {
            "box": "corners upstream-top, downstream-top, downstream-bottom, upstream-bottom; "
                   "top edge box_below px vertically under the surface",
            "x_norm": "(col - box upstream col) / (box downstream col - box upstream col)",
            "light_fraction": "light beads / beads, counted over beads whose centres lie in the box and bin",
            "light_fraction_area": "light disc area / disc area (d^2-weighted) over the same beads",
            "light_fraction_expected": "mean requested probability P(light) over the same beads",
            "target": "requested c_light at the bin centre",
            "references": "heavy_ref and light_ref: same bead positions and sizes, all heavy / all light, "
                          "same illumination, independent camera noise",
        },
    }
    return truth


def make_deposit(scene: DepositScene | None = None, profile=None) -> Deposit:
    """Render a deposit still with light fraction ``profile`` in the bed.

    Parameters
    ----------
    scene : DepositScene, optional
        Geometry and camera (defaults: 1000x540 px, d = 10 px ±10 %, 20°).
    profile : see :func:`as_profile`
        ``c_l(x_norm)`` of the bed; default :func:`logistic_profile`.

    Returns
    -------
    Deposit
    """
    scene = scene or DepositScene()
    prof = as_profile(profile)
    h, w = scene.shape
    surf = scene.surf
    d = float(scene.diameter_px)
    seed = int(scene.seed)
    pk = _pack_heap(scene, surf, d, seed)
    x, y, diam = pk.x, pk.y, pk.diameter
    _, zs = surf.to_surface(x, y)
    flowing = zs > -float(scene.delta_px)
    xn_stream = (x - surf.x0) / (surf.x1 - surf.x0)
    p_light = prof(np.clip(xn_stream, 0.0, 1.0))
    if scene.layer_c is not None:
        p_light = np.where(flowing, float(scene.layer_c), p_light)
    light = _draw_species(scene, x, y, p_light, flowing, seed)

    style = scene.render_style
    kw = dict(heavy_material=scene.heavy_material, light_material=scene.light_material, style=style)
    image = render_frame((h, w), x, y, diam, light, rng=np.random.default_rng([seed, 2]), **kw)
    heavy_ref = render_frame((h, w), x, y, diam, False, rng=np.random.default_rng([seed, 3]), **kw)
    light_ref = render_frame((h, w), x, y, diam, True, rng=np.random.default_rng([seed, 4]), **kw)

    truth = _deposit_truth(scene, prof, surf, style, x, y, diam, light, p_light)
    return Deposit(scene=scene, image=image, heavy_ref=heavy_ref, light_ref=light_ref, x=x, y=y,
                   diameter=diam, light=light, flowing=flowing, truth=truth)

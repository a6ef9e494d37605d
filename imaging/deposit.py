"""The deposit measurement of §2b end to end: box -> rectified strip -> calibration -> c_l(x)."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy.ndimage import gaussian_filter

from heapseg.errors import HeapsegWarning, InputError
from heapseg.geometry import Surface

from .box import box_alpha_deg, box_from_corners, box_from_surface, check_box_in_image
from .calibrate import Calibration, fit_mixtures, out_of_range, two_point
from .io import GreyImage, as_grey
from .profile import column_weights, make_bin_edges, profile_table
from .rectify import Rectifier, box_rectifier
from .surface import detect_free_surface

__all__ = ["DepositResult", "measure_deposit", "deposit_profile"]

#: the deposit's grey-level texture must reach this fraction of the references' (else "no particles")
MIN_TEXTURE_RATIO = 0.2

#: the deposit's bead-scale pixel correlation must reach this fraction of the references' (else noise)
MIN_CORRELATION_RATIO = 0.5

#: fraction of a bin's rectified pixels outside the references' grey-level interval above
#: which the profile comes with a warning, and above which it is refused (see calibrate.out_of_range)
OUTSIDE_WARN = 0.10
OUTSIDE_REFUSE = 0.30
#: a bin's calibrated c_light_raw beyond [-C_RAW_SLACK, 1 + C_RAW_SLACK] is warned about
C_RAW_SLACK = 0.1


@dataclass(frozen=True)
class DepositResult:
    """Everything the deposit measurement produced.

    Parameters
    ----------
    profile : DataFrame
        ``x_norm, c_light, c_light_raw, stderr, n_px[, x_m]``, one row per bin.
    box : ndarray (4, 2)
        Box corners UT, DT, DB, UB (image pixels).
    rectifier : Rectifier
        The affine map (``matrix`` image -> strip, ``inverse`` strip -> image).
    calibration : Calibration
        Reference intensities (per rectified column or means) and any mixture curve.
    alpha_deg : float
        Surface angle: detected, from the given surface, or the box's top edge.
    surface : Surface or None
        The free surface used (given or detected).
    surface_source : str
        ``"given"``, ``"detected"`` or ``"box"``.
    strip : ndarray
        The rectified deposit (grey levels).
    c_strip : ndarray
        The rectified deposit calibrated sample by sample (linear, unclipped).
    image : ndarray
        The (averaged) grey image.
    edges : ndarray
        Bin edges in x_norm.
    px_size : float or None
        Metres per pixel.
    sources : dict
        Where image and references came from (file names, bit depth, frames).
    check : dict
        Calibration sanity (``deposit.json`` "calibration_check"): per bin the
        fraction of the deposit's rectified pixels outside the references'
        grey-level interval (``outside_fraction_bins``), their overall fraction,
        the thresholds, and any warning given.
    """

    profile: pd.DataFrame
    box: np.ndarray
    rectifier: Rectifier
    calibration: Calibration
    alpha_deg: float
    surface: Surface | None
    surface_source: str
    strip: np.ndarray
    c_strip: np.ndarray
    image: np.ndarray
    edges: np.ndarray
    px_size: float | None = None
    sources: dict = field(default_factory=dict)
    check: dict = field(default_factory=dict)

    @property
    def length_px(self) -> float:
        """Streamwise length of the box (its top edge), pixels."""
        d = self.box[1] - self.box[0]
        return float(math.hypot(d[0], d[1]))

    def _bin_references(self) -> dict:
        """Mean reference grey levels over each bin's columns (what calibrated each bin)."""
        w = column_weights(self.rectifier.width, self.edges)
        w = w / w.sum(axis=1, keepdims=True)
        ih = np.broadcast_to(self.calibration.i_heavy, (self.rectifier.width,))
        il = np.broadcast_to(self.calibration.i_light, (self.rectifier.width,))
        return {"i_heavy_bins": (w @ ih).tolist(), "i_light_bins": (w @ il).tolist(),
                "i_deposit_bins": (w @ self.strip.mean(axis=0)).tolist()}

    def to_json(self) -> dict:
        """JSON-ready summary (``deposit.json``)."""
        r = self.rectifier
        out = {
            "units": "px",
            "box": self.box.tolist(),
            "box_order": ["upstream-top", "downstream-top", "downstream-bottom", "upstream-bottom"],
            "affine": {
                "matrix": r.matrix.tolist(),
                "inverse": r.inverse.tolist(),
                "maps": "image (x, y) px -> strip (u, v) samples: [u, v] = matrix @ [x, y, 1]",
                "strip_size": [r.width, r.height],
                "samples_per_px": list(r.samples_per_px),
                "interpolation": "INTER_LINEAR",
            },
            "calibration": {**self.calibration.summary(), **self._bin_references()},
            "alpha_deg": self.alpha_deg,
            "surface": None if self.surface is None else self.surface.points,
            "surface_source": self.surface_source,
            "L_px": self.length_px,
            "bin_edges": self.edges.tolist(),
            "n_bins": int(len(self.edges) - 1),
            "px_size_m": self.px_size,
            "L_m": None if self.px_size is None else self.length_px * self.px_size,
            "mean_c_light": float(np.average(self.profile["c_light_raw"], weights=self.profile["n_px"])),
            "calibration_check": self.check,
            "sources": self.sources,
        }
        return out


def _texture_std(strip: np.ndarray, sigma: float) -> float:
    sm = gaussian_filter(strip, sigma) if sigma > 0 else strip
    return float(np.std(sm))


def _source(g: GreyImage) -> dict:
    return {"file": g.source, "bit_depth": g.bit_depth, "full_scale": g.full_scale, "n_frames": g.n_frames,
            "shape": list(g.data.shape), "channels": g.channels, "colour": g.colour}


def _check_colour(images: list[tuple[str, GreyImage]]) -> None:
    """Colour converts to grey one way for every image: real colour cannot meet grey files."""
    colour = [(n, g) for n, g in images if g.colour]
    grey = [(n, g) for n, g in images if g.channels == 1]
    if colour and grey:
        (cn, cg), (gn, gg) = colour[0], grey[0]
        raise InputError(f"{cn} {cg.source} is in colour but {gn} {gg.source} is grey: colour cannot be converted "
                         f"to the grey of another camera setting; give every image of the measurement in colour "
                         f"or every one in grey")


def _parse_surface(surface):
    if surface is None or isinstance(surface, Surface):
        return surface
    if isinstance(surface, str):
        if surface.strip().lower() == "auto":
            return "auto"
        try:
            surface = [float(v) for v in surface.split(",")]
        except ValueError:
            raise InputError(f"--surface: expected X0,Y0,X1,Y1 or 'auto', got {surface!r}") from None
    return Surface.from_points(surface)


def measure_deposit(image, heavy_ref, light_ref, *, box=None, surface=None, below=None, height=None,
                    columns=None, bins=20, bin_width=None, px_size=None, calibration: str = "columns",
                    ref_smooth: float = 0.0, mixtures=None, light_darker: bool = False,
                    oversample: float = 2.0, n_blocks: int = 16) -> DepositResult:
    """Measure the deposit's light-fraction profile c_l(x) (the paper's §2b).

    Parameters
    ----------
    image : array or path
        The deposit: a still (8/16-bit, grey or colour) or a video / image stack /
        folder of frames of the static bed, averaged over frames.
    heavy_ref, light_ref : array or path
        Pure heavy and pure light beds.  In ``calibration="columns"`` they must
        have the deposit's size and framing; in ``"mean"`` any size.
    box : array_like (4, 2), optional
        Box corners UT, DT, DB, UB in pixels.  Alternatively:
    surface : Surface, 4 numbers, "X0,Y0,X1,Y1" or "auto", optional
        The free surface (upstream point first), or ``"auto"`` to detect it;
        with ``below`` and ``height`` (pixels, vertical) it defines the box.
        Neither ``box`` nor ``surface``: ``"auto"``.
    columns : (xa, xb), optional
        Image columns of the box's upstream and downstream edges (default: the
        surface's extent).
    bins : int
        Number of equal bins in x_norm.
    bin_width : float, optional
        Bin width in metres along the surface (needs ``px_size``); overrides ``bins``.
    px_size : float, optional
        Metres per pixel; adds ``x_m`` to the profile.
    calibration : {"columns", "mean"}
        Per-column references (cancels uneven lighting) or their means.
    ref_smooth : float
        Gaussian sigma of the per-column reference profiles, fraction of the box width.
    mixtures : list of (image, c), optional
        Images of mixtures of known light fraction for a multi-point calibration.
    light_darker : bool
        The light particles are the darker species.
    oversample : float
        Rectified samples per image pixel (>= 1).
    n_blocks : int
        Horizontal slabs used for the standard error.

    Returns
    -------
    DepositResult
    """
    img, href, lref, mix = _read_inputs(image, heavy_ref, light_ref, mixtures)
    shape = img.data.shape
    _check_framing(img, href, lref, calibration)
    if px_size is not None:
        px_size = float(px_size)
        if not (math.isfinite(px_size) and px_size > 0):
            raise InputError(f"--px-size must be > 0 metres per pixel, got {px_size}")
    b, alpha, surf, surf_src = _deposit_box(img, box, surface, below, height, columns)

    rect = box_rectifier(b, oversample=oversample)
    strip = rect.warp(img.normalised)          # each image on its own full scale (bit depth)
    box_w = float(b[1, 0] - b[0, 0])
    box_h = float(b[3, 1] - b[0, 1])
    length_px = float(math.hypot(*(b[1] - b[0])))
    edges = make_bin_edges(bins, bin_width, None if px_size is None else length_px * px_size, n_cols_px=box_w)

    tex_sigma = rect.samples_per_px[0]          # one image pixel, in samples: removes camera noise only
    cal, sh, sl, ref_tex = _two_point(rect, strip, img, href, lref, calibration, ref_smooth, light_darker, tex_sigma)
    s_strip = _sample_fraction(strip, cal)
    if mix:
        cal = _mixture_calibration(cal, mix, rect, shape, calibration)

    prof = profile_table(strip, cal, edges, box_height_px=box_h, box_width_px=box_w, length_px=length_px,
                         px_size=px_size, n_blocks=n_blocks)

    check, frac, where = _range_check(img, strip, sh, sl, edges, cal, calibration)
    _texture_by_bin(img, strip, sh, sl, edges, tex_sigma, ref_tex)
    spp = rect.samples_per_px
    _check_not_noise(img, strip, spp, [(r, spp if r.shape == strip.shape else (1.0, 1.0)) for r in (sh, sl)])
    check["warning"] = _extrapolation_warning(img, prof, frac, where)
    if check["warning"]:
        warnings.warn(check["warning"], HeapsegWarning, stacklevel=2)
    sources = {"image": _source(img), "heavy_ref": _source(href), "light_ref": _source(lref)}
    return DepositResult(profile=prof, box=b, rectifier=rect, calibration=cal, alpha_deg=float(alpha),
                         surface=surf if isinstance(surf, Surface) else None, surface_source=surf_src,
                         strip=strip, c_strip=cal.concentration(s_strip), image=img.normalised, edges=edges,
                         px_size=px_size, sources=sources, check=check)


def _read_inputs(image, heavy_ref, light_ref, mixtures):
    """The deposit, the references and the mixtures as :class:`GreyImage`, all grey or all colour."""
    img = as_grey(image, "image")
    href = as_grey(heavy_ref, "--heavy-ref")
    lref = as_grey(light_ref, "--light-ref")
    mix = []
    for k, item in enumerate(mixtures or []):
        try:
            mimg, mc = item
        except (TypeError, ValueError):
            raise InputError(f"mixture {k}: expected (image, light fraction)") from None
        mix.append((as_grey(mimg, f"mixture {k}"), mc))
    _check_colour([("image", img), ("--heavy-ref", href), ("--light-ref", lref)]
                  + [(f"mixture {k}", m) for k, (m, _) in enumerate(mix)])
    return img, href, lref, mix


def _check_framing(img: GreyImage, href: GreyImage, lref: GreyImage, calibration: str) -> None:
    """The calibration mode is known; per-column references have the deposit's size."""
    shape = img.data.shape
    if calibration not in ("columns", "mean"):
        raise InputError(f"--calibration must be 'columns' or 'mean', got {calibration!r}")
    if calibration == "columns":
        for name, r in (("--heavy-ref", href), ("--light-ref", lref)):
            if r.data.shape != shape:
                raise InputError(
                    f"{name} {r.source} is {r.data.shape[1]}x{r.data.shape[0]} px but the image is "
                    f"{shape[1]}x{shape[0]} px; per-column calibration needs references of the same framing "
                    f"(or use --calibration mean)")


def _deposit_box(img: GreyImage, box, surface, below, height, columns):
    """The box corners, the surface angle, the surface used and where it came from."""
    surf = _parse_surface(surface)
    if box is not None:
        if surf is not None:
            raise InputError("give either --box or --surface, not both")
        b = box_from_corners(box)
        alpha = box_alpha_deg(b)
        surf_src = "box"
    else:
        if surf is None:
            surf = "auto"
        surf_src = "given"
        if surf == "auto":
            surf, _ = detect_free_surface(img)
            surf_src = "detected"
        b = box_from_surface(surf, below, height, columns)
        alpha = surf.alpha_deg
    check_box_in_image(b, img.data.shape, "--box" if surf_src == "box" else "box from --surface/--below/--height")
    return b, alpha, surf, surf_src


def _two_point(rect: Rectifier, strip, img: GreyImage, href: GreyImage, lref: GreyImage, calibration: str,
               ref_smooth: float, light_darker: bool, tex_sigma: float):
    """Two-point calibration from the references; refuses a deposit without bead texture.

    Returns the calibration, the (rectified) heavy and light references and their texture.
    """
    shape = img.data.shape
    if calibration == "columns":
        sh, sl = rect.warp(href.normalised), rect.warp(lref.normalised)
        cal = two_point(sh.mean(axis=0), sl.mean(axis=0), mode="columns", ref_smooth=ref_smooth,
                        light_darker=light_darker, full_scale=True)
        ref_tex = min(_texture_std(sh, tex_sigma), _texture_std(sl, tex_sigma))
    else:
        sh = rect.warp(href.normalised) if href.data.shape == shape else href.normalised
        sl = rect.warp(lref.normalised) if lref.data.shape == shape else lref.normalised
        cal = two_point(sh, sl, mode="mean", light_darker=light_darker, full_scale=True)
        ref_tex = min(_texture_std(sh, tex_sigma if sh.shape != href.data.shape else 1.0),
                      _texture_std(sl, tex_sigma if sl.shape != lref.data.shape else 1.0))
    dep_tex = _texture_std(strip, tex_sigma)
    mean_grey = abs(float(strip.mean())) or 1.0
    if dep_tex < MIN_TEXTURE_RATIO * ref_tex or dep_tex < 1e-3 * mean_grey:
        raise InputError(f"image {img.source}: no particles in the box (grey-level texture {dep_tex:.3g} vs "
                         f"{ref_tex:.3g} in the references)")
    return cal, sh, sl, ref_tex


def _bead_correlation(a: np.ndarray, spp) -> float:
    """Correlation of grey levels two image pixels apart (both axes), lighting trends removed.

    Beads a few pixels wide make it clearly positive; independent noise makes it zero.
    """
    lx, lz = max(1, int(round(2 * spp[0]))), max(1, int(round(2 * spp[1])))
    if a.shape[1] <= lx or a.shape[0] <= lz:
        return float("nan")
    d = a - gaussian_filter(a, (8 * spp[1], 8 * spp[0]))
    with np.errstate(divide="ignore", invalid="ignore"):
        cx = np.corrcoef(d[:, lx:].ravel(), d[:, :-lx].ravel())[0, 1]
        cz = np.corrcoef(d[lz:].ravel(), d[:-lz].ravel())[0, 1]
    return float(0.5 * (cx + cz))


def _check_not_noise(img: GreyImage, strip, spp, refs) -> None:
    """Refuse a deposit whose pixels are independent of their neighbours while the references' are not."""
    dep = _bead_correlation(strip, spp)
    ref = min(_bead_correlation(r, r_spp) for r, r_spp in refs)
    if math.isfinite(dep) and math.isfinite(ref) and ref > 0 and dep < MIN_CORRELATION_RATIO * ref:
        raise InputError(f"image {img.source}: no beads in the box, only noise (grey levels two pixels apart "
                         f"correlate {dep:.2f}, in the references {ref:.2f}): is this a picture of the deposit?")


def _sample_fraction(strip, cal: Calibration):
    """The strip normalised sample by sample between the references (linear; for display)."""
    ih = np.broadcast_to(cal.i_heavy, strip.shape[1:])
    dl = np.broadcast_to(cal.i_light, strip.shape[1:]) - ih
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(np.abs(dl) > 1e-12, (strip - ih) / np.where(np.abs(dl) > 1e-12, dl, 1.0), np.nan)


def _mixture_calibration(cal: Calibration, mix, rect: Rectifier, shape, calibration: str) -> Calibration:
    """The two-point calibration refined by images of mixtures of known light fraction."""
    pts = []
    for mg, mc in mix:
        if calibration == "columns" and mg.data.shape != shape:
            raise InputError(f"mixture {mg.source} is {mg.data.shape[1]}x{mg.data.shape[0]} px, "
                             f"the image {shape[1]}x{shape[0]} px")
        ms = rect.warp(mg.normalised) if mg.data.shape == shape else mg.normalised
        cols = ms.mean(axis=0)
        if calibration == "columns":       # contrast-weighted, as the profile's bins
            s_k = float(np.sum(cols - cal.i_heavy) / np.sum(cal.i_light - cal.i_heavy))
        else:
            s_k = float(cal.normalise(ms.mean())[0])
        pts.append((s_k, float(mc), float(ms.mean())))
    return fit_mixtures(cal, pts)


def _range_check(img: GreyImage, strip, sh, sl, edges, cal: Calibration, calibration: str):
    """Is the deposit inside the grey levels the references span?  Refuses it far outside.

    Returns the ``calibration_check`` record (its ``warning`` still None), the outside
    fraction per bin and a description of the worst bin.
    """
    frac, overall = out_of_range(strip, sh, sl, edges, per_column=calibration == "columns" or sh.shape == strip.shape)
    check = {"outside_fraction_bins": [float(v) for v in frac], "outside_fraction": float(overall),
             "what": "fraction of the deposit's rectified pixels outside the references' grey-level interval "
                     "(0.5-99.5 % quantiles of both references per bin, widened by 5 % of their contrast)",
             "warn_above": OUTSIDE_WARN, "refuse_above": OUTSIDE_REFUSE, "warning": None}
    k = int(np.argmax(frac))
    where = f"{100 * frac[k]:.0f} % in bin {k} (x_norm {edges[k]:.2f}-{edges[k + 1]:.2f}), {100 * overall:.0f} % overall"
    hint = (f"mean deposit grey {strip.mean():.3f} vs references {float(np.mean(cal.i_heavy)):.3f} (heavy) and "
            f"{float(np.mean(cal.i_light)):.3f} (light), fractions of full scale")
    if frac[k] > OUTSIDE_REFUSE:
        raise InputError(f"image {img.source}: the deposit's grey levels are outside the references' range ({where} "
                         f"of the box's pixels; {hint}): check that exposure, gain and lighting are those of the "
                         f"references, that nothing covers the box (lens cap, hand, label) and that the box lies "
                         f"in the bed")
    return check, frac, where


def _texture_by_bin(img: GreyImage, strip, sh, sl, edges, tex_sigma: float, ref_tex: float) -> None:
    """Refuse a bin without bead texture: a flat card over part of the box has grey levels inside the range."""
    owner = np.argmax(column_weights(strip.shape[1], edges), axis=0)
    sm = gaussian_filter(strip, tex_sigma)
    same = sh.shape == strip.shape and sl.shape == strip.shape
    if same:
        smh, sml = gaussian_filter(sh, tex_sigma), gaussian_filter(sl, tex_sigma)
    for kb in range(len(edges) - 1):
        cols = owner == kb
        if not cols.any():
            continue
        ref_b = min(float(np.std(smh[:, cols])), float(np.std(sml[:, cols]))) if same else ref_tex
        if float(np.std(sm[:, cols])) < MIN_TEXTURE_RATIO * ref_b:
            raise InputError(f"image {img.source}: no particles in bin {kb} of the box (x_norm {edges[kb]:.2f}-"
                             f"{edges[kb + 1]:.2f}; grey-level texture {float(np.std(sm[:, cols])):.3g} vs {ref_b:.3g} "
                             f"in the references): check that nothing covers that part of the box and that the "
                             f"box lies in the bed")


def _extrapolation_warning(img: GreyImage, prof: pd.DataFrame, frac, where: str) -> str | None:
    """The warning for bins calibrated beyond the references, or None."""
    raw = prof["c_light_raw"].to_numpy()
    bad_c = np.nonzero((raw < -C_RAW_SLACK) | (raw > 1 + C_RAW_SLACK))[0]
    msgs = []
    if frac[int(np.argmax(frac))] > OUTSIDE_WARN:
        msgs.append(f"{where} of the box's pixels lie outside the references' grey-level range")
    if bad_c.size:
        j = int(bad_c[np.argmax(np.abs(raw[bad_c] - 0.5))])
        msgs.append(f"c_light_raw = {raw[j]:.2f} in bin {j} ({bad_c.size} bins outside "
                    f"[{-C_RAW_SLACK:g}, {1 + C_RAW_SLACK:g}])")
    if not msgs:
        return None
    return (f"image {img.source}: " + "; ".join(msgs) + ": c_light there is extrapolated beyond "
            "the references (check exposure and lighting against them)")


def deposit_profile(image, heavy_ref, light_ref, **kwargs) -> pd.DataFrame:
    """The deposit profile as a DataFrame (``x_norm, c_light, c_light_raw, stderr, n_px[, x_m]``).

    Parameters
    ----------
    image, heavy_ref, light_ref : array or path
        The deposit and the pure heavy and pure light references.
    **kwargs
        Those of :func:`measure_deposit`, which also returns the box, affine map,
        calibration and rectified strip.

    Returns
    -------
    DataFrame
        One row per bin.
    """
    return measure_deposit(image, heavy_ref, light_ref, **kwargs).profile

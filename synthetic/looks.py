"""More bead looks than the paper's four, for testing species labelling.

The four looks of :data:`synthetic.render.MATERIALS` are matte or simply shaded;
real beads are not.  This module adds, as extra :class:`~synthetic.render.Material`
entries (the renderer's optional caustic / refraction / texture / marking terms):

* ``clear_glass`` -- a clear ball lens: little diffuse light, a bright rim, a
  caustic opposite the light, its own sharp highlight, internal texture, and
  mostly what lies *behind* it (the backdrop, inverted and shrunk by the lens);
* ``coloured`` -- a matte coloured bead seen grey by a monochrome camera (mid grey);
* ``coloured_dot`` -- the same with a dark dot painted on it;
* ``marked_ceramic`` -- a white ceramic bead with a dark band (a marking);

and named *looks*: a heavy and a light material under one lighting
(frontal or oblique) over one backdrop (uniform dark, or textured dark or
bright: :func:`make_backdrop`).  :data:`TUNING_LOOKS` are the looks the
species classifier (``heapseg.species``) was developed on;
:data:`HELD_OUT_LOOKS` were kept out of that and are used only to test it.

:func:`render_pure` renders a pure bed of one species (a reference image);
:func:`render_mixed` a mixed bed with the truth.  Both are dense random
packings (:func:`synthetic.packing.pack_discs`) drawn by
:func:`synthetic.render.render_frame`, fully vectorised.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from heapseg.errors import InputError

from .packing import pack_discs
from .render import MATERIALS, Material, RenderStyle, light_direction, render_frame

__all__ = ["LOOK_MATERIALS", "Look", "LOOKS", "TUNING_LOOKS", "HELD_OUT_LOOKS", "make_backdrop",
           "look_style", "render_pure", "render_mixed"]

_glass = Material(albedo=0.08, ambient=0.6, specular=0.8, shininess=120.0, rim=0.45, rim_power=4.0,
                  transmit=0.75, caustic=0.5, caustic_width=0.16, refract=-0.6, texture=0.15,
                  texture_scale=0.45)
_coloured = Material(albedo=0.50, ambient=0.40, specular=0.10, shininess=8.0)

#: The paper's looks plus the extra ones of this module.
LOOK_MATERIALS: dict[str, Material] = {
    **MATERIALS,
    "clear_glass": _glass,
    "coloured": _coloured,
    "coloured_dot": replace(_coloured, mark=0.7, mark_kind="dot", mark_width=0.3),
    "marked_ceramic": replace(MATERIALS["ceramic"], mark=0.6, mark_kind="band", mark_width=0.22),
}


@dataclass(frozen=True)
class Look:
    """A heavy and a light bead look under one lighting over one backdrop.

    Attributes
    ----------
    heavy, light : str
        Keys of :data:`LOOK_MATERIALS`.
    azimuth_deg, elevation_deg : float
        Light direction (:func:`synthetic.render.light_direction`); elevation 90 = frontal.
    backdrop_level, backdrop_contrast : float
        Mean grey level of what lies behind the beads, and the amplitude of its
        texture (0 = uniform).
    backdrop_scale_px : float
        Correlation length of the backdrop texture, pixels.
    """

    heavy: str
    light: str
    azimuth_deg: float = 0.0
    elevation_deg: float = 90.0
    backdrop_level: float = 0.06
    backdrop_contrast: float = 0.0
    backdrop_scale_px: float = 6.0


#: Named looks; the glass-steel pair of the paper's Figure 10 (top) in several guises.
LOOKS: dict[str, Look] = {
    "steel-ceramic": Look("steel", "ceramic"),
    "steel-glass": Look("steel", "glass"),
    "steel-oblique-ceramic": Look("steel", "ceramic", azimuth_deg=200.0, elevation_deg=35.0),
    "hdceramic-ceramic": Look("hd_ceramic", "ceramic", azimuth_deg=240.0, elevation_deg=60.0),
    "steel-clearglass-dark-oblique": Look("steel", "clear_glass", azimuth_deg=225.0, elevation_deg=50.0,
                                          backdrop_level=0.10, backdrop_contrast=0.08),
    # held out of tuning
    "steel-clearglass-bright-oblique": Look("steel", "clear_glass", azimuth_deg=300.0, elevation_deg=45.0,
                                            backdrop_level=0.65, backdrop_contrast=0.15),
    "steel-clearglass-dark-frontal": Look("steel", "clear_glass", backdrop_level=0.05, backdrop_contrast=0.05),
    "steel-clearglass-bright-frontal": Look("steel", "clear_glass", backdrop_level=0.55, backdrop_contrast=0.2,
                                            backdrop_scale_px=4.0),
    "hdceramic-markedceramic": Look("hd_ceramic", "marked_ceramic", azimuth_deg=250.0, elevation_deg=55.0),
    "steel-colouredot-oblique": Look("steel", "coloured_dot", azimuth_deg=160.0, elevation_deg=40.0,
                                     backdrop_level=0.3, backdrop_contrast=0.1),
    # held out from the tuning of the polarity-free locator (ptv.locate polarity "any"): not
    # used to choose its settings (docs/species.md)
    "steel-clearglass-grey-oblique": Look("steel", "clear_glass", azimuth_deg=120.0, elevation_deg=40.0,
                                          backdrop_level=0.35, backdrop_contrast=0.12, backdrop_scale_px=5.0),
    "hdceramic-clearglass-bright-frontal": Look("hd_ceramic", "clear_glass", backdrop_level=0.7,
                                                backdrop_contrast=0.1, backdrop_scale_px=8.0),
    "steel-coloured-bright-oblique": Look("steel", "coloured", azimuth_deg=30.0, elevation_deg=50.0,
                                          backdrop_level=0.6, backdrop_contrast=0.1),
}

#: Looks the species classifier's features and settings were chosen on.
TUNING_LOOKS = ("steel-ceramic", "steel-glass", "steel-oblique-ceramic", "hdceramic-ceramic",
                "steel-clearglass-dark-oblique")
#: Looks kept out of that choice, used only to test it.
HELD_OUT_LOOKS = tuple(k for k in LOOKS if k not in TUNING_LOOKS)


def make_backdrop(shape, level: float, contrast: float = 0.0, scale_px: float = 6.0, seed=0) -> np.ndarray:
    """A backdrop (what lies behind the beads): ``level`` plus smooth random texture.

    Gaussian-filtered white noise of correlation length ``scale_px``,
    normalised to standard deviation ``contrast``, clipped to [0, 1]
    (float32, ``shape``).
    """
    h, w = (int(v) for v in shape)
    if not 0.0 <= level <= 1.0 or contrast < 0:
        raise InputError(f"backdrop level must be in [0, 1] and contrast >= 0, got {level!r}, {contrast!r}")
    out = np.full((h, w), level, np.float32)
    if contrast > 0:
        gen = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        n = cv2.GaussianBlur(gen.standard_normal((h, w)).astype(np.float32), (0, 0), float(scale_px))
        n /= max(float(n.std()), 1e-9)
        out += np.float32(contrast) * n
    return np.clip(out, 0.0, 1.0)


def _look(look) -> Look:
    if isinstance(look, Look):
        return look
    if look not in LOOKS:
        raise InputError(f"look must be one of {sorted(LOOKS)}, got {look!r}")
    return LOOKS[look]


def look_style(look, shape, seed=0, **style_kw) -> RenderStyle:
    """The camera-like :meth:`RenderStyle.experiment` with the look's light, materials and backdrop.

    The backdrop is a fixed function of ``seed`` (the same scene behind a
    reference and a mixed bed of one experiment when the seeds agree).
    """
    lk = _look(look)
    bd = make_backdrop(shape, lk.backdrop_level, lk.backdrop_contrast, lk.backdrop_scale_px, seed)
    kw = dict(background=float(lk.backdrop_level), light_dir=light_direction(lk.azimuth_deg, lk.elevation_deg),
              materials=dict(LOOK_MATERIALS), backdrop=bd if lk.backdrop_contrast > 0 else None)
    kw.update(style_kw)
    return RenderStyle.experiment(**kw)


def _bed(shape, d, seed):
    h, w = shape
    p = pack_discs((d / 2, d / 2, w - d / 2, h - d / 2), d, rng=seed)
    return p


def render_pure(look, species: str, shape=(150, 220), d: float = 10.0, seed=0):
    """A reference image of a pure bed of ``species`` ("heavy" or "light") in the look's lighting.

    Returns ``(frame, x, y)``: the uint8 frame and the true bead centres.
    """
    if species not in ("heavy", "light"):
        raise InputError(f"species must be 'heavy' or 'light', got {species!r}")
    lk = _look(look)
    p = _bed(shape, d, seed)
    style = look_style(lk, shape, seed=seed + 1000)
    img = render_frame(shape, p.x, p.y, p.diameter, species == "light", heavy_material=lk.heavy,
                       light_material=lk.light, style=style, rng=seed)
    return img, p.x, p.y


def render_mixed(look, shape=(150, 300), d: float = 10.0, c_light: float = 0.5, seed=0):
    """A mixed bed (each bead light with probability ``c_light``) in the look's lighting.

    Returns ``(frame, x, y, is_light)`` with the truth per bead.
    """
    lk = _look(look)
    p = _bed(shape, d, seed)
    lt = np.random.default_rng(seed + 7).random(len(p)) < c_light
    style = look_style(lk, shape, seed=seed + 1000)
    img = render_frame(shape, p.x, p.y, p.diameter, lt, heavy_material=lk.heavy,
                       light_material=lk.light, style=style, rng=seed)
    return img, p.x, p.y, lt

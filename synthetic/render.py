"""Render beads as shaded spheres seen from the front, vectorised over particles.

Each particle is drawn into a small square patch (side ``2*ceil(r_max + 1) + 1``
pixels) around its centre; all patches are computed at once with numpy
broadcasting, shape ``(n, P, P)``, and accumulated into the frame with
:func:`numpy.bincount` on flat pixel indices.  There is no Python loop over
particles or pixels (particles are processed in chunks only to bound memory).

Image conventions (``docs/conventions.md``): pixel ``(i, j)`` has its centre at
``(x=j, y=i)`` and covers ``[j-0.5, j+0.5] x [i-0.5, i+0.5]``; y points down.

The look follows the paper's §2b and Figure 2: steel beads dark with a small
bright specular spot, ceramic (zirconium silicate) bright matte white,
high-density ceramic (zirconium oxide) white but slightly greyer and glossier,
glass translucent grey with a bright rim.  Shading model per pixel, with ``n``
the sphere normal, ``l`` the light direction and ``h`` the Blinn half vector
(viewer along +z, towards the camera)::

    I = albedo * (ambient + (1 - ambient) * max(n.l, 0))
        + specular * max(n.h, 0) ** shininess
        + rim_ring(r/R) + transmit * background

Edges are anti-aliased with the exact-to-first-order pixel coverage
``clip(R - r + 0.5, 0, 1)``; a partly covered pixel is shaded at the middle of
its covered part, and ``RenderStyle.supersample`` > 1 averages s x s
sub-samples per pixel instead.  Compositing is additive in coverage
(``frame = bg * (1 - C) + sum(c_i I_i) / max(C, 1)``, ``C = sum c_i``), exact
for non-overlapping discs and a coverage-weighted blend where they overlap.

Under frontal light every profile is radially symmetric, so the intensity
centroid is the true centre; under oblique light it moves towards the light
by :func:`centroid_offset` (and a steel highlight sits at
:func:`highlight_offset`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from heapseg.errors import InputError, check_positive

__all__ = [
    "Material",
    "MATERIALS",
    "RenderStyle",
    "light_direction",
    "render_frame",
    "render_particles",
    "finish_frame",
    "illumination",
    "centroid_offset",
    "highlight_offset",
    "optics_truth",
]


@dataclass(frozen=True)
class Material:
    """Optical parameters of one bead species (intensities on a 0..1 scale).

    Parameters
    ----------
    albedo : float
        Diffuse reflectance.
    ambient : float
        Fraction of the diffuse term that does not depend on the light direction.
    specular : float
        Peak of the Blinn-Phong highlight.
    shininess : float
        Exponent of the highlight (larger = smaller spot).
    rim : float
        Peak brightness of the bright ring (refraction rim of a glass bead),
        ``rim * u**a * (1 - u) / max``, ``u = (r/R)**2``, ``a = rim_power``.
    rim_power : float
        Exponent ``a``: the ring peaks at ``r/R = sqrt(a / (a + 1))``.
    transmit : float
        Fraction of the background seen through the bead (glass).
    caustic, caustic_width : float
        Peak of a bright caustic spot on the side away from the light (a clear
        ball lens focusing the light), Gaussian of sigma ``caustic_width * R``
        centred at ``-0.6 R (l_x, l_y)`` (the bead centre under frontal light).
    refract : float
        With ``RenderStyle.backdrop``: the transmitted backdrop is seen at
        ``centre + refract * (pixel - centre)`` (a ball lens: negative = the
        backdrop behind the bead inverted and shrunk).  0 = straight through.
    texture, texture_scale : float
        Relative amplitude of a fixed pattern of each bead (bubbles,
        striations, surface wear): three plane waves of wavelength
        ``texture_scale * R`` at random angles and phases per bead.
    mark, mark_kind, mark_width : float, str, float
        A dark marking (paint, a coloured band seen grey by the camera): the
        intensity is multiplied by ``1 - mark`` inside a band of half-width
        ``mark_width * R`` through the centre at a random angle per bead
        (``"band"``), or inside a dot of radius ``mark_width * R`` at a random
        place within ``0.45 R`` of the centre (``"dot"``).

    The last five fields are off (0) by default: the four looks of
    :data:`MATERIALS` do not use them.  :func:`centroid_offset` ignores them.
    """

    albedo: float
    ambient: float
    specular: float
    shininess: float
    rim: float = 0.0
    rim_power: float = 2.0
    transmit: float = 0.0
    # --- further looks (synthetic.looks); all off by default, so the four paper looks
    # above render bit for bit as before
    caustic: float = 0.0
    caustic_width: float = 0.2
    refract: float = 0.0
    texture: float = 0.0
    texture_scale: float = 0.4
    mark: float = 0.0
    mark_kind: str = "band"
    mark_width: float = 0.3

    @property
    def has_extras(self) -> bool:
        """True when the look uses a caustic, refraction, texture or marking."""
        return bool(self.caustic or self.refract or self.texture or self.mark)


#: The four bead species of the paper's Table 1.
MATERIALS: dict[str, Material] = {
    # dark with a small bright specular spot (r/R < ~0.2 at half maximum)
    "steel": Material(albedo=0.24, ambient=0.25, specular=1.0, shininess=45.0),
    # bright matte white
    "ceramic": Material(albedo=0.92, ambient=0.40, specular=0.08, shininess=6.0),
    # white, a little greyer and glossier than the zirconium silicate
    "hd_ceramic": Material(albedo=0.80, ambient=0.35, specular=0.30, shininess=25.0),
    # translucent grey with a bright rim and a sharp highlight
    "glass": Material(albedo=0.30, ambient=0.70, specular=0.70, shininess=90.0,
                      rim=0.55, rim_power=3.0, transmit=0.30),
}


def light_direction(azimuth_deg: float = 0.0, elevation_deg: float = 90.0) -> tuple[float, float, float]:
    """Unit light vector in image axes (x right, y down, z towards the camera).

    Parameters
    ----------
    azimuth_deg : float
        Direction in the image plane the light comes from, degrees measured
        from +x towards +y (image down); 180 = from the left, 270 = from above.
    elevation_deg : float
        Angle above the image plane; 90 = frontal (along the camera axis).

    Returns
    -------
    (float, float, float)
        Direction towards the light, unit length.

    Examples
    --------
    >>> [round(v, 6) for v in light_direction(180.0, 0.0)]  # grazing, from the left
    [-1.0, 0.0, 0.0]
    """
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))


@dataclass(frozen=True)
class RenderStyle:
    """Lighting, camera and illumination settings of a rendered frame.

    Parameters
    ----------
    background : float
        Grey level (0..1) of the backdrop where no bead is.
    light_dir : (float, float, float)
        Direction *towards* the light in image axes (x right, y down, z to the
        camera); normalised internally.  Default frontal ``(0, 0, 1)``.
    noise_sigma : float
        Standard deviation of additive Gaussian camera noise (fraction of full scale).
    blur_sigma : float
        Gaussian blur (pixels) applied before the noise (optics / defocus).
    gradient : float
        Peak-to-peak fractional illumination change across the frame.
    gradient_deg : float
        Direction in which the illumination increases, degrees from +x towards +y.
    vignette : float
        Fractional darkening at the frame corners (quadratic in radius).
    bit_depth : int
        8 (uint8) or 16 (uint16) output.
    albedo_jitter : float
        Relative per-bead brightness spread (drawn from ``rng``; 0 = identical beads).
    supersample : int
        Sub-samples per pixel side (1..8) for area-averaged shading.  With 1
        (default) each pixel is shaded once -- at its centre, or for a partly
        covered edge pixel at the middle of its covered part -- which keeps
        intensity centroids within ~0.025 px of the truth for d = 9-11 px;
        2 brings that to ~0.01 px at about twice the cost.
    materials : dict
        Material table; defaults to :data:`MATERIALS`.
    backdrop : numpy.ndarray, optional
        ``(height, width)`` grey levels 0..1 of what lies behind the beads
        (replaces the uniform ``background`` where no bead is, and is what a
        transmitting bead shows, refracted by ``Material.refract``).  Must have
        the frame's shape.  None (default): the uniform ``background``.
    """

    background: float = 0.06
    light_dir: tuple = (0.0, 0.0, 1.0)
    noise_sigma: float = 0.0
    blur_sigma: float = 0.0
    gradient: float = 0.0
    gradient_deg: float = 0.0
    vignette: float = 0.0
    bit_depth: int = 8
    albedo_jitter: float = 0.0
    supersample: int = 1
    materials: dict = field(default_factory=lambda: dict(MATERIALS), compare=False, hash=False)
    backdrop: object = field(default=None, compare=False, hash=False, repr=False)

    def __post_init__(self):
        if not 0.0 <= float(self.background) <= 1.0:
            raise InputError(f"style.background must be in [0, 1], got {self.background!r}")
        ld = np.asarray(self.light_dir, dtype=float)
        if ld.shape != (3,) or not np.all(np.isfinite(ld)) or ld[2] <= 0:
            raise InputError(f"style.light_dir must be 3 finite numbers with z > 0 (towards the camera), got {self.light_dir!r}")
        for name in ("noise_sigma", "blur_sigma", "gradient", "vignette", "albedo_jitter"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"style.{name} must be >= 0, got {v!r}")
        if self.gradient > 1 or self.vignette >= 1:
            raise InputError("style.gradient must be <= 1 and style.vignette < 1")
        if not (isinstance(self.supersample, (int, np.integer)) and 1 <= self.supersample <= 8):
            raise InputError(f"style.supersample must be an integer 1..8, got {self.supersample!r}")
        if self.bit_depth not in (8, 16):
            raise InputError(f"style.bit_depth must be 8 or 16, got {self.bit_depth!r}")

    @property
    def light(self) -> np.ndarray:
        ld = np.asarray(self.light_dir, dtype=float)
        return ld / np.linalg.norm(ld)

    @property
    def max_value(self) -> int:
        return 255 if self.bit_depth == 8 else 65535

    @property
    def dtype(self):
        return np.uint8 if self.bit_depth == 8 else np.uint16

    @classmethod
    def experiment(cls, **kw) -> "RenderStyle":
        """A camera-like preset: slight blur, noise, gradient and vignette."""
        base = dict(noise_sigma=0.012, blur_sigma=0.6, gradient=0.12, gradient_deg=200.0,
                    vignette=0.15, albedo_jitter=0.04)
        base.update(kw)
        return cls(**base)

    def with_(self, **kw) -> "RenderStyle":
        """Copy with some fields changed."""
        return replace(self, **kw)


def _check_materials(style: RenderStyle, heavy_material: str, light_material: str):
    for name, m in (("heavy_material", heavy_material), ("light_material", light_material)):
        if m not in style.materials:
            raise InputError(f"{name} must be one of {sorted(style.materials)}, got {m!r}")
    return style.materials[heavy_material], style.materials[light_material]


def _patch_side(r_max: float) -> int:
    return 2 * int(math.ceil(r_max + 1.0)) + 1


def _ipow(base, e: float):
    """``base ** e``; binary exponentiation (a few multiplies) for integer ``e``."""
    if float(e).is_integer() and 0 < e <= 1024:
        n = int(e)
        out = None
        sq = base
        while n:
            if n & 1:
                out = sq if out is None else out * sq
            n >>= 1
            if n:
                sq = sq * sq
        return out
    return base ** np.float32(e)


def _shade(dx, dy, radius, mat: Material, light, half, background, albedo_scale=1.0, ramp=1.0):
    """Coverage and intensity of spheres of one material at offsets ``dx, dy``.

    Arrays broadcast; ``radius`` and ``albedo_scale`` may be per element.
    Beyond the silhouette (the anti-aliasing ramp) the normal lies in the
    image plane, ``n_z = 0``.
    """
    r = np.hypot(dx, dy)
    cov = radius - r
    cov *= np.float32(ramp)
    cov += np.float32(0.5)
    np.clip(cov, 0.0, 1.0, out=cov)
    # a partly covered pixel is shaded at the middle of its covered part, radially
    # [r - 1/(2 ramp), R] (first-order area average of the shading at the edge);
    # q = r_shade / R is the in-plane length of the normal (1 beyond the silhouette)
    rs = np.where(cov < 1.0, np.float32(0.5) * (r + (radius - np.float32(0.5 / ramp))), r)
    q = rs / radius
    np.minimum(q, 1.0, out=q)
    u2 = q * q
    nz = 1.0 - u2
    np.sqrt(nz, out=nz)
    np.maximum(r, np.float32(1e-6), out=r)
    k = q / r
    nx = dx * k
    ny = dy * k
    ndl = nx * np.float32(light[0])
    ndl += ny * np.float32(light[1])
    ndl += nz * np.float32(light[2])
    np.maximum(ndl, 0.0, out=ndl)
    ndl *= np.float32(1.0 - mat.ambient)
    ndl += np.float32(mat.ambient)
    inten = ndl * (mat.albedo * albedo_scale)
    if mat.specular:
        ndh = nx * np.float32(half[0])
        ndh += ny * np.float32(half[1])
        ndh += nz * np.float32(half[2])
        np.maximum(ndh, 0.0, out=ndh)
        spec = _ipow(ndh, mat.shininess)
        inten += np.float32(mat.specular) * spec
    if mat.rim:
        # ring peaking at (r/R)^2 = a/(a+1) and vanishing smoothly at the silhouette
        a = float(mat.rim_power)
        peak = (a / (a + 1.0)) ** a / (a + 1.0)
        inten += np.float32(mat.rim / peak) * _ipow(u2, a) * (1.0 - u2)
    if mat.transmit:
        inten += np.float32(mat.transmit * background)
    return cov, inten


_N_BEAD_PARAMS = 9  # per-bead random numbers of the extra looks: 3 x (angle, phase), mark angle, dot (r, phi)


def _bead_params(n: int, gen, ids) -> np.ndarray:
    """``(n, 9)`` uniforms in [0, 1) per bead for textures and markings: a fixed function of
    ``ids`` when given (a bead keeps its pattern from frame to frame), else drawn from ``gen``."""
    if ids is not None:
        z = np.asarray(ids, dtype=np.uint64).ravel()
        cols = []
        with np.errstate(over="ignore"):
            for j in range(_N_BEAD_PARAMS):
                v = z * np.uint64(_N_BEAD_PARAMS + 1) + np.uint64(0x632BE59BD9B4E019 + 7919 * j)
                v = (v ^ (v >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
                v = (v ^ (v >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
                v = v ^ (v >> np.uint64(31))
                cols.append((v >> np.uint64(11)).astype(np.float64) / float(1 << 53))
        return np.stack(cols, axis=1).astype(np.float32)
    return gen.random((n, _N_BEAD_PARAMS), dtype=np.float32)


def _look_terms(inten, dx, dy, radius, mat: Material, light, pb, transmitted=None):
    """Add the extra look terms of ``mat`` (caustic, transmitted backdrop, texture, marking)
    to ``inten`` (pixels at offsets ``dx, dy`` from their bead's centre; ``pb`` the bead's
    :func:`_bead_params` per pixel, last axis 9).  Returns the new intensity."""
    ux = dx / radius
    uy = dy / radius
    if transmitted is not None:
        inten = inten + np.float32(mat.transmit) * transmitted
    if mat.caustic:
        cx, cy = -0.6 * float(light[0]), -0.6 * float(light[1])
        g = ((ux - np.float32(cx)) ** 2 + (uy - np.float32(cy)) ** 2) * np.float32(-0.5 / mat.caustic_width ** 2)
        inten = inten + np.float32(mat.caustic) * np.exp(g)
    if mat.texture:
        k = np.float32(2.0 * np.pi / mat.texture_scale)
        t = 0.0
        for j in range(3):
            ang = pb[..., 2 * j] * np.float32(np.pi)
            ph = pb[..., 2 * j + 1] * np.float32(2.0 * np.pi)
            t = t + np.cos(k * (ux * np.cos(ang) + uy * np.sin(ang)) + ph)
        inten = inten * (1.0 + np.float32(mat.texture / 3.0) * t)
    if mat.mark:
        w = np.float32(mat.mark_width)
        if mat.mark_kind == "dot":
            rho = np.float32(0.45) * np.sqrt(pb[..., 7])
            phi = pb[..., 8] * np.float32(2.0 * np.pi)
            dist = np.hypot(ux - rho * np.cos(phi), uy - rho * np.sin(phi))
        else:
            ang = pb[..., 6] * np.float32(np.pi)
            dist = np.abs(uy * np.cos(ang) - ux * np.sin(ang))
        m = np.clip((w - dist) / np.float32(0.1) + np.float32(0.5), 0.0, 1.0)  # soft edge 0.1 R
        inten = inten * (1.0 - np.float32(mat.mark) * m)
    return inten.astype(np.float32, copy=False)


def _sample(img: np.ndarray, x, y) -> np.ndarray:
    """Bilinear sample of ``img`` at ``(x, y)`` (pixel centres at integers), edges clamped."""
    h, w = img.shape
    x = np.clip(x, 0.0, w - 1.0)
    y = np.clip(y, 0.0, h - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.intp), w - 2) if w > 1 else np.zeros(np.shape(x), np.intp)
    y0 = np.minimum(np.floor(y).astype(np.intp), h - 2) if h > 1 else np.zeros(np.shape(y), np.intp)
    fx = (x - x0).astype(np.float32)
    fy = (y - y0).astype(np.float32)
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bot = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    return (top * (1 - fy) + bot * fy).astype(np.float32)


def _check_particles(x, y, diameter, light):
    x = np.asarray(x, dtype=np.float64).ravel()
    y = np.asarray(y, dtype=np.float64).ravel()
    if y.shape != x.shape:
        raise InputError(f"x and y must have the same length, got {x.size} and {y.size}")
    try:
        d = np.broadcast_to(np.asarray(diameter, dtype=np.float64).ravel() if np.ndim(diameter) else diameter,
                            x.shape).astype(np.float64)
        lt = np.broadcast_to(np.asarray(light, dtype=bool).ravel() if np.ndim(light) else bool(light), x.shape)
    except ValueError:
        raise InputError(f"diameter and light must be scalars or have one value per particle ({x.size})") from None
    if x.size and not (np.all(np.isfinite(x)) and np.all(np.isfinite(y)) and np.all(np.isfinite(d))):
        raise InputError("particle x, y, diameter must be finite")
    if x.size and np.any(d <= 0):
        raise InputError("particle diameters must be > 0 pixels")
    return x, y, d, lt


def _id_jitter(ids, n: int, sigma: float) -> np.ndarray:
    """Brightness factors 1 + sigma * N(0, 1)-like noise, a fixed function of bead ids (splitmix64)."""
    z = np.asarray(ids, dtype=np.uint64).ravel()
    if z.size != n:
        raise InputError(f"ids must have one value per particle ({n}), got {z.size}")
    with np.errstate(over="ignore"):
        out = []
        for salt in (np.uint64(0x9E3779B97F4A7C15), np.uint64(0xD1B54A32D192ED03)):
            v = z * np.uint64(2) + salt
            v = (v ^ (v >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            v = (v ^ (v >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            v = v ^ (v >> np.uint64(31))
            out.append((v >> np.uint64(11)).astype(np.float64) / float(1 << 53))
    u1, u2 = np.maximum(out[0], 1e-300), out[1]
    gauss = np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)  # Box-Muller
    return (1.0 + sigma * gauss).astype(np.float32)


def render_particles(shape, x, y, diameter, light, *, heavy_material="steel", light_material="ceramic",
                     style: RenderStyle | None = None, rng=None, chunk: int = 4096, ids=None) -> np.ndarray:
    """Ideal float32 scene (0..1 scale, before illumination, blur, noise, quantisation).

    Parameters
    ----------
    shape, x, y, diameter, light, heavy_material, light_material, style, ids
        As for :func:`render_frame`.
    rng : int or numpy.random.Generator, optional
        Used only for the bead brightness jitter (``style.albedo_jitter``).
    chunk : int
        Beads shaded per vectorised batch (memory against speed).

    Returns
    -------
    scene : ndarray of float32, shape (height, width)
        Grey levels on a 0..1 scale.
    """
    style = style or RenderStyle()
    h, w = check_shape(shape)
    x, y, d, lt = _check_particles(x, y, diameter, light)
    mh, ml = _check_materials(style, heavy_material, light_material)
    lvec = style.light
    half = lvec + np.array([0.0, 0.0, 1.0])
    half = (half / np.linalg.norm(half)).astype(np.float32)
    lvec = lvec.astype(np.float32)
    bg = float(style.background)
    if style.albedo_jitter > 0 and x.size and ids is not None:
        jitter = _id_jitter(ids, x.size, style.albedo_jitter)
    elif style.albedo_jitter > 0 and x.size:
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(0 if rng is None else rng)
        jitter = (1.0 + style.albedo_jitter * gen.standard_normal(x.size)).astype(np.float32)
    else:
        jitter = np.ones(x.size, dtype=np.float32)
    backdrop = None
    if style.backdrop is not None:
        backdrop = np.asarray(style.backdrop, dtype=np.float32)
        if backdrop.shape != (h, w):
            raise InputError(f"style.backdrop must have the frame's shape {(h, w)}, got {backdrop.shape}")
    pbead = None
    if x.size and (mh.has_extras or ml.has_extras):  # (drawn only for the extra looks)
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(0 if rng is None else rng)
        pbead = _bead_params(x.size, gen, ids)

    npx = h * w
    flats, covs, ints = [], [], []
    r_all = 0.5 * d
    # keep only particles whose disc touches the frame
    keep = ((x + r_all + 0.5 >= -0.5) & (x - r_all - 0.5 <= w - 0.5)
            & (y + r_all + 0.5 >= -0.5) & (y - r_all - 0.5 <= h - 0.5))
    if np.any(keep):
        side = _patch_side(float(r_all[keep].max()))
        ss = int(style.supersample)
        reach = 0.5 if ss == 1 else 0.5 * math.sqrt(2.0) + 0.5 / ss
        sub = ((np.arange(ss) + 0.5) / ss - 0.5).astype(np.float32)
        sub_x = np.tile(sub, ss)[:, None]
        sub_y = np.repeat(sub, ss)[:, None]
        off = np.arange(side) - side // 2
        for mat, species in ((mh, ~lt), (ml, lt)):
            idx = np.flatnonzero(keep & species)
            for s in range(0, idx.size, chunk):
                sel = idx[s:s + chunk]
                cx, cy, rad = x[sel], y[sel], r_all[sel].astype(np.float32)
                jx = np.rint(cx).astype(np.int64)[:, None] + off[None, :]  # (n, P) columns
                iy = np.rint(cy).astype(np.int64)[:, None] + off[None, :]  # (n, P) rows
                dx = (jx - cx[:, None]).astype(np.float32)                  # (n, P)
                dy = (iy - cy[:, None]).astype(np.float32)                  # (n, P)
                r2 = dx[:, None, :] ** 2 + dy[:, :, None] ** 2              # (n, P, P)
                valid = ((r2 < (rad[:, None, None] + reach) ** 2)
                         & ((jx >= 0) & (jx < w))[:, None, :] & ((iy >= 0) & (iy < h))[:, :, None])
                pi, ri, ci = np.nonzero(valid)  # shade only the pixels a bead covers
                extra = mat.has_extras or (backdrop is not None and mat.transmit)
                bg_shade = 0.0 if (backdrop is not None and mat.transmit) else bg
                if ss == 1:
                    pdx, pdy, prad = dx[pi, ci], dy[pi, ri], rad[pi]
                    cov, inten = _shade(pdx, pdy, prad, mat, lvec, half, bg_shade, jitter[sel][pi])
                else:  # ss x ss sub-samples per pixel, ramp of width 1/ss each
                    pdx, pdy, prad = dx[pi, ci][None, :] + sub_x, dy[pi, ri][None, :] + sub_y, rad[pi][None, :]
                    cov, inten = _shade(pdx, pdy, prad, mat, lvec, half, bg_shade, jitter[sel][pi][None, :],
                                        ramp=float(ss))
                if extra:
                    trans = None
                    if backdrop is not None and mat.transmit:
                        k = np.float32(mat.refract) if mat.refract else np.float32(1.0)
                        trans = _sample(backdrop, cx[pi] + k * pdx,
                                        cy[pi] + k * pdy)
                    pb = pbead[sel][pi] if pbead is not None else np.zeros((pi.size, _N_BEAD_PARAMS), np.float32)
                    if ss > 1:
                        pb = pb[None, :, :]
                    inten = _look_terms(inten, pdx, pdy, prad, mat, lvec, pb, trans)
                if ss == 1:
                    ci_ = cov * inten
                else:
                    ci_ = (cov * inten).mean(axis=0)
                    cov = cov.mean(axis=0)
                flats.append(iy[pi, ri] * w + jx[pi, ci])
                covs.append(cov)
                ints.append(ci_)
    if not flats:
        return np.full((h, w), bg, dtype=np.float32) if backdrop is None else backdrop.copy()
    flat = np.concatenate(flats)
    csum = np.bincount(flat, weights=np.concatenate(covs), minlength=npx).astype(np.float32)
    isum = np.bincount(flat, weights=np.concatenate(ints), minlength=npx).astype(np.float32)
    if backdrop is None:
        frame = np.float32(bg) * (1.0 - np.minimum(csum, 1.0)) + isum / np.maximum(csum, 1.0)
    else:
        frame = backdrop.ravel() * (1.0 - np.minimum(csum, 1.0)) + isum / np.maximum(csum, 1.0)
    return frame.reshape(h, w)


def check_shape(shape, minimum: int = 1) -> tuple[int, int]:
    """``(height, width)`` as ints, each at least ``minimum`` pixels, else InputError."""
    try:
        h, w = (int(v) for v in shape)
    except (TypeError, ValueError):
        raise InputError(f"shape must be (height, width), got {shape!r}") from None
    if h < minimum or w < minimum:
        raise InputError(f"shape must be at least {minimum}x{minimum} pixels, got {shape!r}")
    return h, w



def illumination(shape, style: RenderStyle) -> np.ndarray:
    """Multiplicative illumination field (1 = nominal): linear gradient times vignette.

    ``1 + gradient * (s - 1/2)`` with ``s`` in [0, 1] the position across the
    frame along ``gradient_deg``, times ``1 - vignette * rho^2`` with ``rho`` the
    distance from the frame centre over the half diagonal.  Cached (read-only).
    """
    h, w = check_shape(shape)
    return _illumination(h, w, float(style.gradient), float(style.gradient_deg), float(style.vignette))


@functools.lru_cache(maxsize=8)
def _illumination(h, w, gradient, gradient_deg, vignette):
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    field_ = np.ones((h, w), dtype=np.float32)
    if gradient > 0:
        g = math.radians(gradient_deg)
        proj = xx * math.cos(g) + yy * math.sin(g)
        lo, hi = proj.min(), proj.max()
        s = (proj - lo) / (hi - lo) if hi > lo else np.zeros_like(proj)
        field_ *= 1.0 + gradient * (s - 0.5)
    if vignette > 0:
        cy, cx = (h - 1) / 2, (w - 1) / 2
        rho2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (cx * cx + cy * cy + 1e-12)
        field_ *= 1.0 - vignette * rho2
    field_.setflags(write=False)
    return field_


def finish_frame(scene: np.ndarray, style: RenderStyle | None = None, rng=None, *, illum=None) -> np.ndarray:
    """Illumination, blur, noise and quantisation of an ideal scene -> uint8/uint16 frame.

    Parameters
    ----------
    scene : ndarray, shape (height, width)
        Ideal grey levels on a 0..1 scale (:func:`render_particles`).
    style : RenderStyle, optional
        Camera settings (gradient, vignette, blur, noise, bit depth).
    rng : int or numpy.random.Generator, optional
        Seed or generator of the camera noise (None: an unseeded generator).
    illum : ndarray, optional
        A precomputed :func:`illumination` field (videos reuse it).

    Returns
    -------
    frame : ndarray
        uint8 (``bit_depth=8``) or uint16 (``bit_depth=16``).
    """
    style = style or RenderStyle()
    img = np.asarray(scene, dtype=np.float32)
    if style.gradient > 0 or style.vignette > 0:
        img = img * (illumination(img.shape, style) if illum is None else illum)
    if style.blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=float(style.blur_sigma), borderType=cv2.BORDER_REFLECT)
    if style.noise_sigma > 0:
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        img = img + gen.standard_normal(img.shape, dtype=np.float32) * np.float32(style.noise_sigma)
    mx = style.max_value
    return np.rint(np.clip(img, 0.0, 1.0) * mx).astype(style.dtype)


def render_frame(shape, x, y, diameter, light, *, heavy_material: str = "steel", light_material: str = "ceramic",
                 style: RenderStyle | None = None, rng=None, ids=None) -> np.ndarray:
    """Render beads into a camera frame.

    Parameters
    ----------
    shape : (int, int)
        ``(height, width)`` of the frame, pixels.
    x, y : array_like of float
        Sub-pixel particle centres, pixels (pixel centres at integers, y down).
    diameter : array_like of float or float
        Particle diameters, pixels.
    light : array_like of bool or bool
        True for the light species (drawn with ``light_material``), False heavy.
    heavy_material, light_material : str
        One of ``"steel"``, ``"glass"``, ``"ceramic"``, ``"hd_ceramic"``.
    style : RenderStyle, optional
        Lighting and camera settings (default: frontal light, no noise, 8-bit).
    rng : int or numpy.random.Generator, optional
        Seed or generator for the bead brightness jitter and the camera noise;
        ``None`` means seed 0, so the output is always deterministic.
    ids : array_like of int, optional
        Persistent bead identities (videos): the brightness jitter is then a
        fixed function of each id, so a bead keeps its brightness from frame
        to frame instead of flickering.

    Returns
    -------
    numpy.ndarray
        ``(height, width)`` uint8 (``bit_depth=8``) or uint16 (``bit_depth=16``).
    """
    style = style or RenderStyle()
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(0 if rng is None else rng)
    scene = render_particles(shape, x, y, diameter, light, heavy_material=heavy_material,
                             light_material=light_material, style=style, rng=gen, ids=ids)
    return finish_frame(scene, style, gen)


def centroid_offset(diameter: float, material: str = "ceramic", style: RenderStyle | None = None,
                    n: int = 801) -> tuple[float, float]:
    """Ideal shift of a bead's intensity centroid from its centre, pixels ``(dx, dy)``.

    The centroid is that of ``I - background`` over the bead's disc (the
    weight an ordinary centroid of a bright bead on a background uses); it is
    computed by quadrature of the continuous shading model on an ``n x n``
    grid, so it holds for any sub-pixel position (before blur and noise).
    Frontal light gives ``(0, 0)``; oblique light moves the centroid towards
    the light.  The shift is proportional to the diameter (the shading depends
    on ``r / R`` only) and is for the nominal albedo (``albedo_jitter`` moves
    it by a few thousandths of a pixel).

    Parameters
    ----------
    diameter : float
        Bead diameter, pixels.
    material : str
        Species name in ``style.materials``.
    style : RenderStyle, optional
        Supplies the light direction and background.
    n : int
        Quadrature points per side of the grid.

    Returns
    -------
    dx, dy : float
        Centroid minus centre, pixels.

    Examples
    --------
    >>> [round(v, 6) for v in centroid_offset(10.0)]  # frontal light
    [0.0, 0.0]
    """
    style = style or RenderStyle()
    if material not in style.materials:
        raise InputError(f"material must be one of {sorted(style.materials)}, got {material!r}")
    rad = 0.5 * check_positive(diameter, "diameter")
    ux, uy = _unit_centroid_offset(style.materials[material], tuple(map(float, style.light)),
                                   float(style.background), int(n))
    return rad * ux, rad * uy


@functools.lru_cache(maxsize=256)
def _unit_centroid_offset(mat: Material, light: tuple, background: float, n: int):
    """Centroid shift of a unit-radius bead (the shading depends on r/R only)."""
    u = (np.arange(n) + 0.5) / n * 2 - 1  # cell centres on [-1, 1]
    dx = u[None, :]
    dy = u[:, None]
    inside = (dx * dx + dy * dy) <= 1.0
    lvec = np.asarray(light)
    half = (lvec + [0, 0, 1]) / np.linalg.norm(lvec + [0, 0, 1])
    _, inten = _shade(dx, dy, 1.0, mat, lvec, half, background, ramp=n / 2.0)
    wgt = np.where(inside, inten - background, 0.0)
    tot = wgt.sum()
    return float((wgt * dx).sum() / tot), float((wgt * dy).sum() / tot)


def highlight_offset(diameter: float, style: RenderStyle | None = None) -> tuple[float, float]:
    """Position of the specular highlight relative to the centre, pixels ``(dx, dy)``.

    The Blinn-Phong peak is where the sphere normal equals the half vector
    ``h = normalise(l + v)``, i.e. at ``R * (h_x, h_y)``; this is where a
    detector keyed on steel highlights finds the bead.

    Parameters
    ----------
    diameter : float
        Bead diameter, pixels.
    style : RenderStyle, optional
        Supplies the light direction (default frontal).

    Returns
    -------
    dx, dy : float
        Highlight minus centre, pixels.

    Examples
    --------
    >>> highlight_offset(10.0)  # frontal light: at the centre
    (0.0, 0.0)
    """
    style = style or RenderStyle()
    lvec = style.light
    half = (lvec + [0, 0, 1]) / np.linalg.norm(lvec + [0, 0, 1])
    rad = 0.5 * float(diameter)
    return float(rad * half[0]), float(rad * half[1])


def optics_truth(style: RenderStyle | None, heavy_material: str, light_material: str, diameter: float) -> dict:
    """What the lighting does to bead centroids, for a ``truth.json`` section.

    ``centroid_offset_px`` (per species, at the mean ``diameter``) is
    :func:`centroid_offset`; it scales with the diameter, so
    ``centroid_offset_per_diameter`` times a bead's own diameter gives its
    shift.  ``highlight_offset_px`` is where a specular highlight sits.
    All zero under frontal light.

    Parameters
    ----------
    style : RenderStyle or None
        The lighting (None: frontal).
    heavy_material, light_material : str
        Species names in ``style.materials``.
    diameter : float
        Mean bead diameter, pixels.

    Returns
    -------
    optics : dict
        ``light_dir``, ``units``, ``definition``, ``centroid_offset_px`` and
        ``centroid_offset_per_diameter`` (per species ``[dx, dy]``),
        ``highlight_offset_px``.
    """
    style = style or RenderStyle()
    out = {"light_dir": [float(v) for v in style.light], "units": "px",
           "definition": "intensity centroid of (I - background) over the bead minus its true centre",
           "centroid_offset_px": {}, "centroid_offset_per_diameter": {}}
    for species, mat in (("heavy", heavy_material), ("light", light_material)):
        dx, dy = centroid_offset(1.0, mat, style)
        out["centroid_offset_per_diameter"][species] = [dx, dy]
        out["centroid_offset_px"][species] = [dx * diameter, dy * diameter]
    out["highlight_offset_px"] = list(highlight_offset(diameter, style))
    return out

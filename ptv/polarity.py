"""``polarity="auto"``: which locator finds the beads, chosen on the data.

The blob locator (``"bright"``) finds beads that are brighter than their surroundings
(ceramic, steel with its highlight) and is the fastest; clear glass is a bright rim around
what lies behind it, not a blob, and the blob locator finds only a fraction of it.  The
radial-symmetry locator (``"any"``, :func:`ptv.locate.symmetry_map`) finds both.

:func:`choose_polarity` locates the beads of the pure references (or, without them, of the
first frames) with both and keeps ``"bright"`` unless ``"any"`` finds at least
:data:`GAIN` more beads: a bed of one species is close-packed, so the locator that finds
the larger count is the one that finds the beads at their packing density, and one that
misses a species leaves holes.  :func:`check_reference_counts` warns when one reference
yields far fewer beads than the other (a locator that misses one species).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from heapseg.ptv.locate import LocateParams, locate_array
from heapseg.species.classifier import SpeciesWarning

__all__ = ["GAIN", "CANDIDATES", "PolarityChoice", "choose_polarity", "check_reference_counts"]

#: "any" is chosen when it finds this fraction more beads than "bright" (on either
#: reference, or on the first frames)
GAIN = 0.05

#: The locators compared, in order of preference (the first is kept unless another gains).
CANDIDATES = ("bright", "any")

#: A reference whose bead density is below this fraction of the other's gets a warning.
REF_RATIO = 0.7


@dataclass(frozen=True)
class PolarityChoice:
    """The locator chosen for ``polarity="auto"`` and why.

    Attributes
    ----------
    polarity : str
        ``"bright"`` or ``"any"``.
    basis : str
        ``"references"`` (the pure heavy and light beds) or ``"frames"`` (the first frames).
    counts : dict
        Beads located per candidate: ``{candidate: {"heavy": n, "light": n}}`` on the
        references, ``{candidate: {"frames": n}}`` on the frames.
    reason : str
        One line saying which was chosen and why.
    """

    polarity: str
    basis: str
    counts: dict = field(default_factory=dict)
    reason: str = ""

    def to_dict(self) -> dict:
        """``{"polarity", "basis", "counts", "reason"}`` (as ``kinematics.json`` holds it)."""
        return {"polarity": self.polarity, "basis": self.basis, "counts": self.counts, "reason": self.reason}


def _count(images, diameter_px: float, polarity: str, background) -> int:
    lp = LocateParams(diameter_px, polarity=polarity)
    n = 0
    for img in images:
        bg = background if background is not None and background.shape == img.shape else None
        n += len(locate_array(img, lp, background=bg))
    return n


def choose_polarity(diameter_px: float, *, frames=None, heavy_ref=None, light_ref=None,
                    background=None) -> PolarityChoice:
    """Choose the locator of ``polarity="auto"``.

    Parameters
    ----------
    diameter_px : float
        Bead diameter, pixels.
    frames : list of ndarray, optional
        The first grey frames of the video (used without references).
    heavy_ref, light_ref : list of ndarray, optional
        Frames of the pure heavy and light references (used when both are given).
    background : ndarray, optional
        Static background subtracted before locating (where it has the image's shape).

    Returns
    -------
    PolarityChoice
        ``"any"`` when it finds at least :data:`GAIN` more beads than ``"bright"`` on either
        reference (or on the frames), else ``"bright"``.
    """
    if heavy_ref and light_ref:
        counts = {c: {"heavy": _count(heavy_ref[:1], diameter_px, c, background),
                      "light": _count(light_ref[:1], diameter_px, c, background)} for c in CANDIDATES}
        basis = "references"
    elif frames:
        counts = {c: {"frames": _count(frames, diameter_px, c, background)} for c in CANDIDATES}
        basis = "frames"
    else:
        return PolarityChoice("bright", "none", {}, "polarity auto: nothing to choose on; bright")
    base, alt = counts["bright"], counts["any"]
    gains = {k: (alt[k] / base[k] - 1.0) if base[k] else math.inf if alt[k] else 0.0 for k in base}
    key = max(gains, key=gains.get)
    chosen = "any" if gains[key] >= GAIN else "bright"
    shown = ", ".join(f"{k} {base[k]} bright / {alt[k]} any" for k in base)
    where = "reference beads" if basis == "references" else "beads in the first frames"
    why = (f"'any' finds {gains[key]:+.0%} more {where} ({key})" if chosen == "any" else
           f"'any' finds no more than {GAIN:.0%} more {where}")
    return PolarityChoice(chosen, basis, counts, f"polarity auto -> {chosen}: {why} ({shown})")


def check_reference_counts(n_heavy: int, n_light: int, area_heavy: float, area_light: float,
                           polarity: str) -> None:
    """Warn (:class:`SpeciesWarning`) when one reference yields far fewer beads per area than the
    other: both are close-packed beds of the same beads, so the locator misses one species."""
    if n_heavy <= 0 or n_light <= 0 or area_heavy <= 0 or area_light <= 0:
        return
    rh, rl = n_heavy / area_heavy, n_light / area_light
    low, other = ("light", "heavy") if rl < rh else ("heavy", "light")
    ratio = min(rh, rl) / max(rh, rl)
    if ratio < REF_RATIO:
        hint = " (try polarity \"any\" for clear glass)" if polarity != "any" else ""
        warnings.warn(f"the {low} reference yields {ratio:.0%} of the {other} reference's bead density "
                      f"({n_heavy} heavy / {n_light} light beads with polarity {polarity!r}): the locator "
                      f"misses {low} beads{hint}", SpeciesWarning, stacklevel=3)


"""Species labellers that a :class:`heapseg.ptv.Tracker` is given: they label the band's beads
frame by frame and turn the released rows into each track's species (paper §2b).

- :class:`ClassifierLabeller`: a reference-trained :class:`SpeciesClassifier` labels every
  ``label_every``-th frame; each track takes the mean log-odds of its labelled rows
  (:func:`heapseg.species.track_p_light`'s rule, summed as the rows stream past).
- :class:`ThresholdLabeller`: without references, the appearance threshold learned on the
  first frames (:func:`learn_species`), checked by :func:`learn_unsupervised` against c0.

Both use the rows' two species columns the same way: a labeller's :meth:`frame_data` gives
them per bead, its :meth:`species_of` turns them into ``is_bright, conf, p_light``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import numpy as np

from heapseg.errors import InputError
from heapseg.species.classifier import (
    SpeciesClassifier,
    SpeciesWarning,
    label_positions,
)
from heapseg.species.features import features_at
from heapseg.species.threshold import SpeciesModel, label_species
from heapseg.species.unsupervised import learn_unsupervised

__all__ = ["ClassifierLabeller", "ThresholdLabeller", "make_labeller"]


class ClassifierLabeller:
    """Labels from a reference-trained classifier, one per track.

    Parameters
    ----------
    classifier : SpeciesClassifier
        From :func:`heapseg.ptv.train_from_references`.
    label_every : int
        Label every k-th frame; ``k <= min_length`` puts a labelled frame in every gap-free track.
    """

    def __init__(self, classifier: SpeciesClassifier, label_every: int = 1):
        self.classifier = classifier
        self.label_every = max(1, int(label_every))
        self._pl_sum = np.zeros(0)  # per particle: summed log-odds of p_light and labelled rows
        self._pl_n = np.zeros(0)
        self.n_unlabelled = 0

    keeps_images = True

    def wants_image(self, i: int) -> bool:
        """Whether frame ``i``'s image is needed for the labels (safe from another thread)."""
        return i % self.label_every == 0

    def frame_data(self, img, f: np.ndarray, model: SpeciesModel) -> np.ndarray:
        """``(n, 2)``: ``p_light`` and its confidence per bead of a labelled frame, NaN otherwise."""
        if img is None:
            return np.full((len(f), 2), np.nan)
        _, conf, pl = label_positions(img, f[:, 0], f[:, 1], self.classifier)
        return np.c_[pl, np.round(conf, 4)]

    def accumulate(self, raw: np.ndarray) -> None:
        """Sum the released rows' ``p_light`` log-odds per track (every block of rows once)."""
        if not len(raw):
            return
        pid = raw[:, 1].astype(np.int64)
        ok = np.isfinite(raw[:, 4])
        n = int(pid.max()) + 1
        if n > len(self._pl_sum):
            self._pl_sum = np.r_[self._pl_sum, np.zeros(n - len(self._pl_sum))]
            self._pl_n = np.r_[self._pl_n, np.zeros(n - len(self._pl_n))]
        # a track's p_light: its rows' mean log-odds (a row shrunk towards 0.5 as atypical does
        # not drag a track whose other rows are sure; consistently unsure rows stay unsure)
        pr = np.clip(raw[ok, 4], 1e-6, 1 - 1e-6)
        self._pl_sum += np.bincount(pid[ok], np.log(pr / (1 - pr)), minlength=len(self._pl_sum))
        self._pl_n += np.bincount(pid[ok], minlength=len(self._pl_n))

    def species_of(self, raw: np.ndarray, model: SpeciesModel):
        """``(raw, model, p_light)``: the rows of tracks seen on a labelled frame, each with its
        track's label and confidence, the names light/heavy, and the track's P(light)."""
        pid = raw[:, 1].astype(np.int64)
        n = self._pl_n[pid] if len(self._pl_n) else np.zeros(len(raw))
        seen = n > 0
        self.n_unlabelled += int((~seen).sum())
        raw, pid = raw[seen], pid[seen]
        pl = 1.0 / (1.0 + np.exp(-self._pl_sum[pid] / self._pl_n[pid]))
        raw = raw.copy()
        raw[:, 4] = pl > 0.5
        raw[:, 5] = np.round(np.where(pl > 0.5, pl, 1 - pl), 4)
        return raw, replace(model, bright="light", dark="heavy"), pl

    def summary(self, model: SpeciesModel, checks) -> dict:
        """``kinematics.json["species_model"]``: the classifier's ``to_dict`` with the cadence."""
        out = self.classifier.to_dict()
        out.update(label_every=self.label_every, labels="per track: mean log-odds of p_light over its labelled rows",
                   tracks_labelled=int((self._pl_n > 0).sum()), rows_dropped_unlabelled=int(self.n_unlabelled))
        return out


class ThresholdLabeller:
    """Labels from the appearance threshold (brighter = light), checked without references.

    Parameters
    ----------
    c0 : float, optional
        Light fraction of the feed, for the check near the inlet.
    """

    keeps_images = False

    def __init__(self, c0: float | None = None):
        self.c0 = c0
        self.classifier = None
        self.n_unlabelled = 0

    def wants_image(self, i: int) -> bool:
        return False

    def frame_data(self, img, f: np.ndarray, model: SpeciesModel) -> np.ndarray:
        """``(n, 2)``: whether each bead is of the bright species, and the label's confidence."""
        _, conf = label_species(f[:, 3], model)
        is_bright = (f[:, 3] > model.threshold).astype(float)
        return np.c_[is_bright, np.round(conf, 4)]

    def accumulate(self, raw: np.ndarray) -> None:
        return None

    def species_of(self, raw: np.ndarray, model: SpeciesModel):
        """``(raw, model, p_light)``: the threshold's posterior as P(light) (not calibrated:
        the checks say so)."""
        p_light = np.where((raw[:, 4] > 0.5) == (model.bright == "light"), raw[:, 5], 1 - raw[:, 5])
        return raw, model, p_light

    def check(self, images_and_features, surface, band, d: float, model: SpeciesModel):
        """The unsupervised checks on the set-up frames' band beads: the separation of the two
        appearance classes, the labelled light fraction near the inlet (x_s < 0.2 L) against
        ``c0`` (:func:`learn_unsupervised`), and the same c0 check of the threshold labels that
        are used.  One :class:`SpeciesWarning` line when a check fails.

        ``images_and_features``: ``(image, features)`` of each set-up frame; ``band``:
        ``(zmin, zmax)`` of the tracked band, pixels.  Returns the checks (dict) or None."""
        fs, inlet, app = [], [], []
        for img, f in images_and_features:
            xs, zs = surface.to_surface(f[:, 0], f[:, 1])
            sel = (zs > band[0]) & (zs < band[1]) & (xs > 0) & (xs < surface.length)
            fs.append(features_at(img, f[sel, 0], f[sel, 1], d))
            inlet.append(xs[sel] < 0.2 * surface.length)
            app.append(f[sel, 3])
        if not fs:
            return None
        fs, inlet, app = np.concatenate(fs), np.concatenate(inlet), np.concatenate(app)
        try:
            _, checks = learn_unsupervised(fs, c0=self.c0, near_inlet=inlet if inlet.any() else None,
                                           diameter_px=d, warn=False)
        except InputError as exc:  # too few beads: nothing to check
            return {"ok": None, "problems": [str(exc)]}
        checks = dict(checks)
        # the labels actually used: the appearance threshold (brighter = light)
        problems = [q for q in checks["problems"] if not q.startswith("which class is light")]
        if self.c0 is not None and inlet.any():
            frac = float(np.mean(app[inlet] > model.threshold))
            tol = max(0.06, 3.0 * math.sqrt(self.c0 * (1 - self.c0) / int(inlet.sum())))
            checks["threshold_light_fraction"] = frac
            if abs(frac - self.c0) > tol:
                problems.append(f"the threshold labels' light fraction near the inlet {frac:.2f} disagrees with "
                                f"c0 {self.c0:.2f} (tolerance {tol:.2f})")
        checks["warning"] = None
        if problems:
            checks["warning"] = ("species labels without references may be wrong: " + "; ".join(problems)
                                 + "; give pure heavy/light reference images (--heavy-ref/--light-ref)")
            warnings.warn(checks["warning"], SpeciesWarning, stacklevel=2)
        return checks

    def summary(self, model: SpeciesModel, checks) -> dict:
        """``kinematics.json["species_model"]``: the threshold model with the unsupervised checks."""
        out = {"kind": "threshold", **model.to_dict()}
        if checks is not None:
            out["checks"] = checks
            out["warning"] = checks.get("warning")
        return out


def make_labeller(classifier: SpeciesClassifier | None = None, c0: float | None = None, label_every: int = 1):
    """The labeller for a tracker.

    Parameters
    ----------
    classifier : SpeciesClassifier, optional
        Trained classifier; gives a :class:`ClassifierLabeller`.
    c0 : float, optional
        Light fraction of the feed, for the :class:`ThresholdLabeller` used without
        a classifier.
    label_every : int
        Frames between labellings (:class:`ClassifierLabeller` only).

    Returns
    -------
    ClassifierLabeller or ThresholdLabeller
    """
    if classifier is not None:
        return ClassifierLabeller(classifier, label_every)
    return ThresholdLabeller(c0)

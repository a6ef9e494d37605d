"""species: which beads are light and which heavy (paper §2b).

fit_classifier(heavy_features, light_features, diameter_px) -> SpeciesClassifier
    A classifier of bead-appearance features (:func:`features_at`) trained on the beads of
    pure heavy and pure light references (located by
    :func:`heapseg.ptv.train_from_references`), with its cross-validated accuracy.
learn_unsupervised(features, c0=...)
    Two appearance classes without references, checked against the feed's c0.
learn_species / label_species
    The one-number appearance threshold (the fallback without references).
track_p_light / track_species
    The one rule for a track's species: the mean log-odds of its rows' p_light.

Names are loaded on first use (``lazy_loader``; the list is ``__init__.pyi``).
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach_stub(__name__, __file__)

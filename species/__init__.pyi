# Public names of heapseg.species (read by lazy_loader, and by IDEs and type checkers).
from .classifier import (SpeciesClassifier, SpeciesWarning, fit_classifier, label_frame, label_positions,
                         reliability_table)
from .features import FEATURE_NAMES, SHIFTS, features_at, features_shifted
from .labeller import ClassifierLabeller, ThresholdLabeller, make_labeller
from .rule import draw_track_species, label_tracks, track_label, track_p_light, track_species
from .threshold import SpeciesModel, label_species, learn_species
from .unsupervised import IDENTITY_PRIOR, learn_unsupervised

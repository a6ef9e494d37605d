# Public names of heapseg.segregation (read by lazy_loader, and by IDEs and type checkers).
from .bootstrap import bootstrap_interval
from .estimate import (C_PAPER, SPECIES, SegregationResult, SegregationWarning, asymmetry_curve, correlation_time,
                       density_constant, detection_probability, measure_segregation, summary_line)
from .io import read_track_folder, run_segregation
from .plot import plot_segregation

# Public names of heapseg (read by lazy_loader, and by IDEs and type checkers).
from . import (batch, chain, errors, experiment, frames, geometry, imaging, io, kinematics, model, ptv, report,
               segregation, species, synthetic)
from .chain import Results, StepFailed, run_experiment
from .experiment import Experiment, load_experiment

# Public names of heapseg.kinematics (read by lazy_loader, and by IDEs and type checkers).
from .accumulate import FieldAccumulator, lag_grid
from .diffusion import DiffusionWarning, diffusion, converged_window, layer_diffusion
from .fields import (MAX_LAG_FRAMES, Bins, bin_edges, bin_fields, displacements, fit_k, fit_surface_velocity,
                     flow_rate, surface_profiles, u_model, w_model)
from .io import write_kinematics
from .plot import plot_diffusion, plot_kinematics
from .result import GeometryWarning, Kinematics, compute_kinematics, kinematics_from, surface_level

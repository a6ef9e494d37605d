"""kinematics: the flowing layer's fields, δ, k, q, rise velocity and D from tracks (paper §3).

compute_kinematics(tracks, ...) -> Kinematics
    The one door: every quantity of §3 from an in-memory tracks table.
FieldAccumulator, kinematics_from
    The same from a stream of track chunks (memory flat): ``add`` then ``add_residual``
    the chunks, then :func:`kinematics_from`.
Bins, bin_fields, surface_profiles, fit_surface_velocity, fit_k, flow_rate, diffusion
    The steps (eqs. 3.1-3.2, §3d).
plot_kinematics, plot_diffusion
    Figures 4, 5 and 9.

Names are loaded on first use (``lazy_loader``; the list is ``__init__.pyi``).
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach_stub(__name__, __file__)

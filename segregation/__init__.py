"""segregation: the species' segregation velocity and S_D (paper eq. 3.3, Figures 7a, 13).

measure_segregation(tracks, kin, dt=1) -> SegregationResult
    w_s,i against γ̇ (1 - c_i), fitted through the origin, with a bootstrap interval over
    tracks that includes the labelling uncertainty.
run_segregation(folder, density_ratio, diameter)
    The same on a ``heap-ptv track`` folder, written into it (``heap-ptv segregation``).
plot_segregation
    The figure.

Names are loaded on first use (``lazy_loader``; the list is ``__init__.pyi``).
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach_stub(__name__, __file__)

"""heapseg: granular density-segregation experiments on a quasi-2D bounded heap.

The distribution installs one top-level package, ``heapseg``, holding the scientific
packages (their sources sit at the top of the source tree, mapped into this namespace by
``pyproject.toml``):

* ``heapseg.imaging``: deposit stills -> the light-particle concentration c_l(x);
* ``heapseg.ptv``: videos -> located beads -> tracks;
* ``heapseg.species``: which beads are light and which heavy;
* ``heapseg.kinematics``: tracks -> fields, δ, k, q, D;
* ``heapseg.segregation``: tracks -> the segregation velocity and S_D;
* ``heapseg.model``: the continuum model (eq. 4.2), its fit and its comparison;
* ``heapseg.synthetic``: test data with exact ground truth;

the leaf utilities that every package may import (``heapseg.errors``, ``heapseg.io``,
``heapseg.geometry``, ``heapseg.frames``), and the chain, the one thin place that ties
them into an experiment report (``heapseg.experiment``, ``heapseg.chain``,
``heapseg.batch``, ``heapseg.report``; the CLI ``heapseg``).

Names are loaded on first use (``lazy_loader``; the list is ``__init__.pyi``).
"""

import lazy_loader as _lazy

__version__ = "0.1.0"

__getattr__, __dir__, _all = _lazy.attach_stub(__name__, __file__)
__all__ = [*_all, "__version__"]

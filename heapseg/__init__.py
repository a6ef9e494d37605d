"""heapseg: granular density-segregation experiments on a quasi-2D bounded heap.

The distribution installs one top-level package, ``heapseg``, holding four
scientific packages -- ``heapseg.model``, ``heapseg.synthetic``,
``heapseg.imaging`` and ``heapseg.ptv`` (their sources sit at the top of the
source tree, mapped into this namespace by ``pyproject.toml``) -- and

* ``heapseg.errors`` and ``heapseg.io``: leaf utilities (one-line user errors,
  atomic output) that every package may import; they import nothing of the
  four packages;
* ``heapseg.pipeline`` (and its CLI ``heapseg``): the one thin place that ties
  imaging, PTV and the model into a single experiment report.
"""

__version__ = "0.1.0"

__all__ = ["run_experiment", "Results", "__version__"]


def __getattr__(name):
    # heapseg.run_experiment / heapseg.Results, imported on first use (heapseg.errors and
    # heapseg.io, which every package imports, must not pull in the whole chain)
    if name in ("run_experiment", "Results", "StepFailed"):
        from . import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module 'heapseg' has no attribute {name!r}")

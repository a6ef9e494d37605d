"""Synthetic heap images and videos with exact ground truth (``heap-synth``).

* :mod:`synthetic.render` -- beads as shaded spheres (sub-pixel centres,
  anti-aliased edges; steel, ceramic, high-density ceramic and glass looks),
  camera noise, blur, uneven illumination, 8- or 16-bit output.
* :mod:`synthetic.packing` -- dense, nearly touching random disc packings.
* :mod:`synthetic.deposit` -- deposit stills with a given c_l(x), pure
  references and the realised per-bin light fraction.
* :mod:`synthetic.video` / :mod:`synthetic.flow` / :mod:`synthetic.writers`
  -- lazily generated videos of steady heap flow with trajectories and
  kinematic truth.
* :mod:`synthetic.experiment` -- a complete small experiment with
  ``truth.json`` and ``experiment.toml``.
"""

from .deposit import (Deposit, DepositScene, as_profile, default_surface, logistic_profile, make_deposit,
                      model_profile, realised_fraction)
from .experiment import CASES, ExperimentSetup, write_experiment
from .packing import Packing, pack_discs
from .video import HeapVideo, write_trajectories
from .writers import write_video
from .render import (MATERIALS, Material, RenderStyle, centroid_offset, finish_frame, highlight_offset,
                     light_direction, optics_truth, render_frame, render_particles)

__all__ = [
    "MATERIALS", "Material", "RenderStyle", "centroid_offset", "finish_frame", "highlight_offset",
    "light_direction", "optics_truth", "render_frame", "render_particles",
    "Packing", "pack_discs",
    "Deposit", "DepositScene", "as_profile", "default_surface", "logistic_profile", "make_deposit",
    "model_profile", "realised_fraction",
    "CASES", "ExperimentSetup", "write_experiment",
    "HeapVideo", "write_trajectories", "write_video",
]


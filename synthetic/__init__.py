"""Synthetic heap images and videos with exact ground truth (``heap-synth``).

Rendering (:mod:`synthetic.render`): beads as shaded spheres with sub-pixel
centres, anti-aliased edges and species-specific looks (steel, ceramic,
high-density ceramic, glass), camera noise, blur, uneven illumination and
8- or 16-bit output.
"""

from .render import (MATERIALS, Material, RenderStyle, centroid_offset, finish_frame, highlight_offset,
                     light_direction, render_frame, render_particles)

__all__ = [
    "MATERIALS", "Material", "RenderStyle", "centroid_offset", "finish_frame", "highlight_offset",
    "light_direction", "render_frame", "render_particles",
]

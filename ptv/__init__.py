"""ptv: particle tracking velocimetry of heap flows (paper §2b, §3) on trackpy.

Locate beads, follow the rising free surface, link them into tracks and write the tracks
table; the fields, δ, D (:mod:`heapseg.kinematics`), the species labels
(:mod:`heapseg.species`) and the segregation velocity (:mod:`heapseg.segregation`) are
measured on those tracks.

Public API
----------
track_frames(video, diameter_px, surface="auto", ...) -> tracks DataFrame
    Locate and link a video in memory (trackpy's ``frame, particle, x, y`` plus ``xs, zs``
    in the rising surface frame, ``species``, ``species_conf``, ``p_light``).
track(video, diameter_px, out, ...) / rebin(folder, bins)
    The same written into a folder (``tracks.parquet``, ``field.csv``, ``profiles.csv``,
    ``kinematics.json``, figures), streamed with flat memory; re-bin a folder's tracks.
load_tracks(folder) -> (tracks, summary)
Tracker
    Surface following, band, species labelling and linking, one frame at a time.
locate_frame, LocateParams, StreamLinker, link_frames, surface_from_positions, open_video
    The steps, one by one.

Names are loaded on first use (``lazy_loader``; the list is ``__init__.pyi``): ``heap-ptv
track`` imports what tracking needs, not the segregation analysis.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach_stub(__name__, __file__)

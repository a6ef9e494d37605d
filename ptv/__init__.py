"""ptv: particle tracking velocimetry of heap flows (paper §2b, §3) on trackpy.

Public API
----------
track(video, diameter_px, out, surface="auto", fps=None, px_size=None, frames=None, bins=Bins())
    Video -> kinematics folder (tracks.csv.gz, field.csv, profiles.csv, kinematics.json, figures).
kinematics(folder, bins=Bins())
    Recompute the fields of a track folder with other bins.
compute_kinematics(tracks, d, dt, bins)
    The same from an in-memory tracks table (unit-agnostic); FieldAccumulator +
    kinematics_from for streams of track chunks.
open_video, locate_frame, StreamLinker, detect_surface, and the binning functions of ptv.fields.
measure_segregation(tracks, kin, dt=1) / run_segregation(folder, density_ratio, diameter)
    Species segregation velocity and S_D (paper Figure 7a, eq. 3.3) with a bootstrap CI over tracks.
"""

from .fields import (Bins, FieldAccumulator, Kinematics, bin_fields, compute_kinematics, diffusion,
                     displacements, fit_k, fit_surface_velocity, flow_rate, kinematics_from, surface_profiles,
                     u_model, w_model)
from .frames import FrameRange, open_video
from .link import LinkParams, StreamLinker, link_frames
from .locate import LocateParams, learn_species, label_species, locate_frame
from .pipeline import TrackParams, kinematics, load_tracks, track
from .segregation import (SegregationResult, SegregationWarning, asymmetry_curve, density_constant,
                          detection_probability, measure_segregation, run_segregation)
from .surface import detect_surface, fit_rise

__all__ = ["track", "kinematics", "load_tracks", "TrackParams", "compute_kinematics", "Kinematics", "Bins",
           "FieldAccumulator", "kinematics_from", "u_model", "w_model",
           "displacements", "bin_fields", "surface_profiles", "fit_surface_velocity", "fit_k", "flow_rate",
           "diffusion", "open_video", "FrameRange", "LocateParams", "locate_frame", "learn_species",
           "label_species", "LinkParams", "StreamLinker", "link_frames", "detect_surface", "fit_rise",
           "measure_segregation", "run_segregation", "SegregationResult", "SegregationWarning",
           "asymmetry_curve", "density_constant", "detection_probability"]

"""ptv: particle tracking velocimetry of heap flows (paper §2b, §3) on trackpy.

Public API
----------
track_frames(video, diameter_px, surface="auto", fps=None, px_size=None, ...) -> tracks DataFrame
    Locate and link a video in memory (trackpy's frame, particle, x, y plus xs, zs, species,
    species_conf); made by a Tracker, which takes frames one by one.
kinematics(tracks, bins=Bins()) -> Kinematics
    Fields, profiles, delta, k, q, rise velocity and D of a tracks table.
track(video, diameter_px, out, ...) / rebin(folder, bins)
    The same written into a folder (tracks.parquet, field.csv, profiles.csv, kinematics.json,
    figures), streamed with flat memory; re-bin a folder's tracks.
load_tracks(folder) -> (tracks, summary)
compute_kinematics(tracks, d, dt, bins)
    The same from an in-memory tracks table (unit-agnostic); FieldAccumulator +
    kinematics_from for streams of track chunks.
open_video, locate_frame, StreamLinker, detect_surface, and the binning functions of ptv.fields.
measure_segregation(tracks, kin, dt=1) / run_segregation(folder, density_ratio, diameter)
    Species segregation velocity and S_D (paper Figure 7a, eq. 3.3) with a bootstrap CI over tracks.
"""

# The names are imported on first use (PEP 562): ``heap-ptv track`` loads what tracking
# needs, not the segregation analysis (scipy.sparse) or what the other commands use.
_WHERE = {
    "fields": ("Bins", "FieldAccumulator", "Kinematics", "bin_fields", "compute_kinematics", "diffusion",
               "displacements", "fit_k", "fit_surface_velocity", "flow_rate", "kinematics_from",
               "surface_profiles", "u_model", "w_model"),
    "frames": ("FrameRange", "open_video"),
    "link": ("LinkParams", "StreamLinker", "link_frames"),
    "locate": ("LocateParams", "learn_species", "label_species", "locate_frame"),
    "pipeline": ("TrackParams", "Tracker", "kinematics", "load_tracks", "read_tracks", "rebin", "track",
                 "track_frames"),
    "segregation": ("SegregationResult", "SegregationWarning", "asymmetry_curve", "density_constant",
                    "detection_probability", "measure_segregation", "run_segregation"),
    "surface": ("detect_surface", "fit_rise"),
}
_MODULE_OF = {name: mod for mod, names in _WHERE.items() for name in names}

__all__ = ["track_frames", "Tracker", "kinematics", "track", "rebin", "load_tracks", "read_tracks", "TrackParams",
           "compute_kinematics", "Kinematics", "Bins",
           "FieldAccumulator", "kinematics_from", "u_model", "w_model",
           "displacements", "bin_fields", "surface_profiles", "fit_surface_velocity", "fit_k", "flow_rate",
           "diffusion", "open_video", "FrameRange", "LocateParams", "locate_frame", "learn_species",
           "label_species", "LinkParams", "StreamLinker", "link_frames", "detect_surface", "fit_rise",
           "measure_segregation", "run_segregation", "SegregationResult", "SegregationWarning",
           "asymmetry_curve", "density_constant", "detection_probability"]


def __getattr__(name):
    mod = _MODULE_OF.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f"{__name__}.{mod}"), name)
    globals()[name] = value  # (the next access is a plain attribute)
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))

# Public names of heapseg.ptv (read by lazy_loader, and by IDEs and type checkers).
from . import parallel
from .image_frame import NOT_MEASURED, ImageField, image_field
from .link import LinkParams, PredictiveLinker, StreamLinker, link_frames
from .locate import POLARITIES, LocateParams, band_strips, locate_array, locate_frame, symmetry_map
from .predict import FlowPredictor, seed_velocity
from .references import reference_features, train_from_references
from .run import FrameRange, open_video, rebin, resolve_polarity, track, track_frames, train_species
from .surface import check_surface_in_frame, fit_rise, slide_rate, surface_from_positions, surface_offset, to_rising_frame
from .tracker import LAG, Setup, Tracker, TrackParams, rows_table, tracking_summary
from .tracks_io import TRACK_COLUMNS, TRACKS_FILE, TracksWriter, load_tracks, read_tracks, write_tracks

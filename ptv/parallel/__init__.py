"""Long videos in parallel segments, stitched and resumable, and the locating worker pool.

- :mod:`.plan`: cut a video into segments (:func:`plan`);
- :mod:`.segments`: track the segments on a process pool or a Dask cluster (:func:`run_segments`);
- :mod:`.stitch`: join the segments' tracks (:func:`stitch`);
- :mod:`.staging`: the resumable staging area (:func:`staging_key`, :func:`clean_staging`);
- :mod:`.stream`: one decoder feeding locating worker processes (:func:`locate_stream`).
"""

from heapseg.ptv.parallel.plan import (
           ALIGN,
           MIN_SEGMENT,
           OVERLAP,
           SEGMENT_FRAMES,
           Segment,
           plan,
)
from heapseg.ptv.parallel.segments import find_offset, run_segment, run_segments
from heapseg.ptv.parallel.staging import STAGING, clean_staging, staging_key
from heapseg.ptv.parallel.stitch import stitch
from heapseg.ptv.parallel.stream import choose_start_method, locate_stream

__all__ = ["plan", "Segment", "run_segments", "run_segment", "find_offset", "stitch", "staging_key",
           "clean_staging", "locate_stream", "choose_start_method", "SEGMENT_FRAMES", "MIN_SEGMENT",
           "OVERLAP", "ALIGN", "STAGING"]

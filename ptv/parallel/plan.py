"""Long videos in parallel segments, stitched, and resumable (``heap-ptv track --workers N``).

A video of many frames is cut into contiguous segments (:func:`plan`); each is decoded
(one seek), located and linked by its own worker process (:func:`run_segment`), which
starts ``OVERLAP`` frames before its segment (the *warm-up*: the end of the previous
segment) so that its surface estimate, band and flow predictor have settled when its own
frames begin.  The set-up (surface, species model) is that of the video's first frames,
made once in the calling process and given to every segment (:class:`Setup`).

Stitching (:func:`stitch`): segment ``k`` and ``k - 1`` both hold the frame just before
segment ``k`` begins; there each track of segment ``k`` is matched to the track of
segment ``k - 1`` at the same position and takes its id, so a track is segment ``k - 1``'s
up to that frame and segment ``k``'s after it (segment ``k``'s warm-up rows are dropped).
The links are therefore those of a sequential run except where segment ``k``'s settled
state differs from the sequential one's (the surface estimate fitted on fewer frames moves
the band's edges by a fraction of a pixel; the predictor's running mean forgot its seed):
``tests/test_ptv_segments.py`` measures it.  The stub filter (``min_length``) is applied
after stitching, to whole tracks.

Resuming: every finished segment is written under the output folder's staging area,
``OUT/.heapseg-staging/track-KEY/`` (``seg-00003.npy`` rows, then ``seg-00003.json`` last:
the mark that it is complete; both renamed into place), KEY a hash of the video (path,
size, modification time), the frame range, every tracking parameter and the segment
layout, so a changed command never reuses another's segments.  The same command after a
crash (``kill -9`` included) tracks only the segments without their mark, and writes
the same outputs as an uninterrupted run.  The staging folder is removed once the outputs
are in place.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from heapseg.errors import InputError

__all__ = ["SEGMENT_FRAMES", "MIN_SEGMENT", "OVERLAP", "ALIGN", "Segment", "plan"]

#: default frames per segment (a finished segment is what a crash can no longer lose)
SEGMENT_FRAMES = 1000
#: shortest segment made to give every worker one (shorter videos are tracked in one stream)
MIN_SEGMENT = 200
#: warm-up frames before each segment (a multiple of the Tracker's 10-frame surface update)
OVERLAP = 20
#: segment boundaries fall on multiples of this many frames (the surface update's cadence)
ALIGN = 10


@dataclass(frozen=True)
class Segment:
    """One segment of a video tracked by its own worker (:func:`plan`).

    Parameters
    ----------
    k : int
        Segment number, from 0.
    warm : int
        Position (in the video's selected frames) where its tracking starts,
        ``<= lo``: the warm-up frames ``warm:lo`` are tracked, not kept.
    lo, hi : int
        Positions ``lo:hi`` of the frames it keeps.
    """

    k: int
    warm: int
    lo: int
    hi: int


def plan(n: int, workers: int, segment_frames: int | None = None, overlap: int = OVERLAP) -> list[Segment]:
    """Cut ``n`` frames into segments for ``workers`` processes.

    ``ceil(n / segment_frames)`` segments, or more (at most ``workers``, each at least
    :data:`MIN_SEGMENT` frames) so that every worker has one; boundaries on multiples of
    :data:`ALIGN`.

    Parameters
    ----------
    n : int
        Frames to track.
    workers : int
        Worker processes.
    segment_frames : int, optional
        Frames per segment (default :data:`SEGMENT_FRAMES`; 0: one stream).
    overlap : int
        Warm-up frames before each segment but the first (:data:`OVERLAP`).

    Returns
    -------
    segments : list of Segment
        In order; ``[]`` for a single segment (a short video, ``workers < 1`` or
        ``segment_frames = 0``): track in one stream.

    Examples
    --------
    >>> [(s.warm, s.lo, s.hi) for s in plan(2500, workers=2)]
    [(0, 0, 830), (810, 830, 1670), (1650, 1670, 2500)]
    >>> plan(150, workers=2)
    []
    """
    seg = SEGMENT_FRAMES if segment_frames is None else int(segment_frames)
    if seg < 0:
        raise InputError(f"segment_frames must be >= 0, got {segment_frames}")
    if seg == 0 or workers < 1:
        return []
    seg = max(seg, 2 * ALIGN)
    m = max(math.ceil(n / seg), min(int(workers), n // max(MIN_SEGMENT, 1)))
    cuts = sorted({0, n, *(int(round(n * j / m / ALIGN)) * ALIGN for j in range(1, m))})
    cuts = [c for c in cuts if 0 <= c <= n]
    if len(cuts) <= 2:
        return []
    return [Segment(k, max(0, a - overlap) if k else 0, a, b) for k, (a, b) in enumerate(zip(cuts[:-1], cuts[1:]))]


# --- the staging area -------------------------------------------------------------


# --- one segment (a worker) ----------------------------------------------------------


# --- stitching ----------------------------------------------------------------------



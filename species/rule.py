"""The one per-track species rule: a track's label and its probability of being light
from its rows (paper §2b), and labelling a tracks table with a reference classifier."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from heapseg.errors import InputError
from heapseg.species.classifier import SpeciesClassifier
from heapseg.species.features import features_shifted

__all__ = ["track_label", "track_p_light", "track_species", "draw_track_species", "label_tracks"]


def track_label(tracks: pd.DataFrame) -> pd.Series:
    """One species per track from its rows' labels.

    The label with the largest summed confidence (``species_conf``, 1 where missing);
    ``""`` for a tie or no label.

    Parameters
    ----------
    tracks : DataFrame
        ``particle, species`` (``"light"``/``"heavy"``) and optionally ``species_conf``.

    Returns
    -------
    Series
        ``"light"``, ``"heavy"`` or ``""`` per particle id.
    """
    lab = tracks["species"]
    conf = tracks["species_conf"].fillna(1.0) if "species_conf" in tracks else pd.Series(1.0, index=tracks.index)
    score = np.where(lab == "light", conf, np.where(lab == "heavy", -conf, 0.0))
    tot = pd.Series(score, index=tracks.index).groupby(tracks["particle"]).sum()
    return pd.Series(np.where(tot > 0, "light", np.where(tot < 0, "heavy", "")), index=tot.index)


def track_p_light(tracks: pd.DataFrame, labels: pd.Series | None = None) -> pd.Series:
    """The one rule for a track's probability of being light.

    The mean log-odds of its rows' ``p_light`` (the rows of one bead are not independent
    looks at it -- the same bead, neighbours and lighting -- so their odds are averaged,
    not multiplied; a row shrunk towards 1/2 as atypical does not drag a track whose other
    rows are sure); exactly 0 or 1 when every row says so.  The tracker forms each track's
    label by the same rule as the rows stream past (:class:`heapseg.ptv.Tracker`).
    Tracks without ``p_light`` take their label (:func:`track_label`): 1 light, 0 heavy,
    NaN unlabelled.

    Parameters
    ----------
    tracks : DataFrame
        ``particle`` and ``p_light`` (or ``species``).
    labels : Series, optional
        :func:`track_label` of ``tracks`` if already computed.

    Returns
    -------
    Series
        P(light) per particle id.
    """
    if "particle" not in tracks.columns or ("p_light" not in tracks.columns and "species" not in tracks.columns):
        raise InputError("track_p_light: tracks need columns 'particle' and 'p_light' "
                         "(from label_frame / label_tracks) or 'species'")
    if labels is None and "species" in tracks.columns:
        labels = track_label(tracks)
    if "p_light" not in tracks.columns:
        return pd.Series(np.where(labels == "light", 1.0, np.where(labels == "heavy", 0.0, np.nan)),
                         index=labels.index)
    pl = pd.to_numeric(tracks["p_light"], errors="coerce").clip(0.0, 1.0)
    pc = pl.clip(1e-6, 1 - 1e-6)
    g = pd.DataFrame({"lo": np.log(pc / (1 - pc)), "p": pl}).groupby(tracks["particle"].to_numpy())
    q = 1.0 / (1.0 + np.exp(-g["lo"].mean()))
    q = q.mask(g["p"].min() == 1.0, 1.0).mask(g["p"].max() == 0.0, 0.0)
    if labels is None:
        return q
    q = q.reindex(labels.index)
    hard = pd.Series(np.where(labels == "light", 1.0, np.where(labels == "heavy", 0.0, np.nan)), index=labels.index)
    return q.where(q.notna(), hard)


def track_species(tracks: pd.DataFrame) -> pd.DataFrame:
    """One label per track from :func:`track_p_light`, on every row of the track.

    Rows without ``p_light`` (frames that were not labelled: a tracker may label every
    k-th frame only) get their track's label.  ``species_conf`` is the track's
    ``max(p, 1 - p)``; tracks with no labelled row get NaN and no species.

    Parameters
    ----------
    tracks : pandas.DataFrame
        Columns ``particle`` and ``p_light`` (NaN where not labelled).

    Returns
    -------
    tracks : pandas.DataFrame
        A copy with ``species`` and ``species_conf`` set per track.
    """
    pt = track_p_light(tracks).reindex(tracks["particle"]).to_numpy()
    light = pt > 0.5
    species = np.where(np.isnan(pt), None, np.where(light, "light", "heavy"))
    return tracks.assign(species=species, species_conf=np.where(light, pt, 1 - pt))



def draw_track_species(tracks: pd.DataFrame, rng=None) -> pd.DataFrame:
    """One random labelling of the tracks: each track light with probability :func:`track_p_light`.

    For a segregation bootstrap that includes the labelling uncertainty: redraw the labels in
    every bootstrap replicate.

    Parameters
    ----------
    tracks : pandas.DataFrame
        Columns ``particle`` and ``p_light``.
    rng : numpy.random.Generator or int, optional
        Random source (or its seed).

    Returns
    -------
    tracks : pandas.DataFrame
        ``tracks`` with ``species`` replaced (the same label on every row of a track)
        and ``species_conf`` set to 1.
    """
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    pt = track_p_light(tracks)
    light = pd.Series(gen.random(len(pt)) < pt.fillna(0.5).to_numpy(), index=pt.index)
    lt = light.reindex(tracks["particle"]).to_numpy()
    return tracks.assign(species=np.where(lt, "light", "heavy"), species_conf=1.0)



def label_tracks(tracks: pd.DataFrame, frames, classifier: SpeciesClassifier,
                 diameter_px: float | None = None) -> pd.DataFrame:
    """:func:`label_frame` over a tracks table: a label on every row.

    ``frames`` maps a frame index to its grey image: a sequence / array indexed by
    frame number, a dict, or a :class:`heapseg.frames.Video` (read once, streamed).
    Rows of frames it does not hold keep NaN labels.

    Parameters
    ----------
    tracks : pandas.DataFrame
        Columns ``frame, particle, x, y``.
    frames : sequence, dict or heapseg.frames.Video
        The grey images by frame number.
    classifier : SpeciesClassifier
        The trained classifier.
    diameter_px : float, optional
        Bead diameter (default the classifier's).

    Returns
    -------
    tracks : pandas.DataFrame
        A copy with per-row ``species``, ``species_conf`` and ``p_light`` (NaN where
        not labelled); :func:`track_species` then gives one label per track.
    """
    for c in ("frame", "x", "y"):
        if c not in tracks.columns:
            raise InputError(f"label_tracks: tracks need column '{c}'")
    d = classifier.diameter_px if diameter_px is None else diameter_px
    if not (d and math.isfinite(d)):
        raise InputError("label_tracks: the bead diameter is unknown (pass diameter_px)")
    x = tracks["x"].to_numpy(float)
    y = tracks["y"].to_numpy(float)
    p = np.full(len(tracks), np.nan)
    groups = tracks.groupby("frame").indices
    if hasattr(frames, "frames") and callable(frames.frames):
        it = frames.frames()
    elif isinstance(frames, dict):
        it = ((int(k), v) for k, v in frames.items())
    else:
        it = enumerate(frames)
    for i, img in it:
        idx = groups.get(i)
        if idx is not None and len(idx):
            p[idx] = classifier.p_light(features_shifted(img, x[idx], y[idx], d))
    light = p > 0.5
    species = np.where(np.isnan(p), None, np.where(light, classifier.names[1], classifier.names[0]))
    return tracks.assign(species=species, species_conf=np.where(light, p, 1 - p), p_light=p)

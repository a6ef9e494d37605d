"""imaging: deposit concentration profiles c_l(x) from heap images (Xiao et al. 2016, §2b).

A box in the fixed bed under the flowing layer is mapped by one affine
transform onto a rectangle whose columns each hold material deposited at one
streamwise position; the mean grey level per column, calibrated between images
of pure heavy and pure light beds, is the light concentration of the deposit.

Public API
----------
deposit_profile(image, heavy_ref, light_ref, *, box=None, surface=None, below=None,
                height=None, columns=None, bins=20, bin_width=None, px_size=None, ...)
    -> DataFrame ``x_norm, c_light, c_light_raw, stderr, n_px[, x_m]``
measure_deposit(...) -> DepositResult
    the same with the box, affine map, calibration, alpha_deg and rectified strip
detect_free_surface(image) -> (Surface, alpha_deg)
    automatic free surface and repose angle
deposit_figure(result, fig=None) -> matplotlib Figure (deposit.png)
read_grey(path) -> GreyImage
    a still, or a video / stack averaged frame by frame
"""

from .deposit import DepositResult, deposit_profile, measure_deposit
from .io import GreyImage, read_grey
from .surface import detect_free_surface


def deposit_figure(result, title=None, truth=None, fig=None):
    """Three-panel figure: image with box, rectified strip, profile.

    Parameters
    ----------
    result : DepositResult
        The measurement to draw (:func:`measure_deposit`).
    title : str, optional
        Figure title.
    truth : (x_norm, c) arrays, optional
        A reference profile drawn for comparison.
    fig : matplotlib.figure.Figure, optional
        An empty figure to draw into; default a new one.

    Returns
    -------
    matplotlib.figure.Figure
        See :func:`heapseg.imaging.plot.deposit_figure`.
    """
    from .plot import deposit_figure as _fig  # lazy: matplotlib only when a figure is drawn

    return _fig(result, title=title, truth=truth, fig=fig)


__all__ = ["deposit_profile", "measure_deposit", "DepositResult", "detect_free_surface", "deposit_figure",
           "read_grey", "GreyImage"]

"""Writing a :class:`~heapseg.kinematics.Kinematics` into a folder: the tables as CSV, the
summary as ``kinematics.json`` and the two figures."""

from __future__ import annotations

from pathlib import Path

from heapseg.io import save_figure, write_json
from heapseg.kinematics.result import Kinematics

__all__ = ["write_kinematics"]


def write_kinematics(folder, kin: Kinematics) -> None:
    """Write a kinematics result into ``folder``.

    Files: ``field.csv, profiles.csv, diffusion.csv, kinematics.json, kinematics.png,
    diffusion.png`` (not atomically: see :func:`heapseg.io.output_dir`).

    Parameters
    ----------
    folder : str or Path
        Output folder (created if missing).
    kin : Kinematics
        The result of :func:`compute_kinematics`.
    """
    # (matplotlib on first use: heap-ptv's other commands do not draw)
    from heapseg.kinematics.plot import plot_diffusion, plot_kinematics

    folder = Path(folder)
    kin.field.drop(columns=["ix", "iz"], errors="ignore").to_csv(folder / "field.csv", index=False)
    kin.profiles.to_csv(folder / "profiles.csv", index=False)
    kin.diffusion.to_csv(folder / "diffusion.csv", index=False)
    write_json(folder / "kinematics.json", kin.summary)
    save_figure(plot_kinematics(kin), folder / "kinematics.png", tight=False)  # layout set by subplots_adjust
    save_figure(plot_diffusion(kin), folder / "diffusion.png", tight=False)

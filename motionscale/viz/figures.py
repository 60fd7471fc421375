"""Matplotlib figures: pyplot on the Agg backend, one colour sequence, a row of pictures, and
saving (atomically, format from the file suffix, figure closed afterwards)."""

from __future__ import annotations

import os
from pathlib import Path

from motionscale.io import atomic_write


def save_figure(fig, path: str | os.PathLike, **savefig_kwargs) -> Path:
    """Save ``fig`` to ``path`` (``.png``, ``.pdf``, ``.svg`` ...) atomically and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    try:
        with atomic_write(path, "wb") as handle:
            fig.savefig(handle, format=path.suffix.lstrip(".") or "png", **savefig_kwargs)
    finally:
        plt.close(fig)
    return path


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_plot(fig, path: str | os.PathLike) -> Path:
    """Save a chart of the scaling and study reports (130 dpi, trimmed to its content) and close it."""
    return save_figure(fig, path, dpi=130, bbox_inches="tight")


def colors(n: int):
    """``n`` colours of one sequence (viridis, without its palest yellow), one per curve."""
    import numpy as np

    return pyplot().get_cmap("viridis")(np.linspace(0.0, 0.9, max(n, 1)))


def image_row(images: list[tuple[str, str | os.PathLike]], title: str, path: str | os.PathLike, *,
              panel: tuple[float, float] = (4.5, 4.8)) -> Path:
    """Pictures side by side (``(caption, image file)`` each, captions above them) under one
    title, each panel ``panel`` inches; saved as :func:`save_plot` does."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(images), figsize=(panel[0] * len(images), panel[1]), squeeze=False)
    for ax, (caption, image) in zip(axes[0], images):
        ax.imshow(plt.imread(image))
        ax.set_title(caption, fontsize=10)
        ax.axis("off")
    fig.suptitle(title, fontsize=9)
    return save_plot(fig, path)

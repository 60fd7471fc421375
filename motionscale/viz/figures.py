"""Writing matplotlib figures: atomically, format from the file suffix, figure closed afterwards."""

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

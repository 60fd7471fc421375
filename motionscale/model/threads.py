"""torch's CPU threads for the length of a block."""

from __future__ import annotations

import contextlib


@contextlib.contextmanager
def torch_threads(threads: int):
    """torch's CPU threads set to ``threads`` (0: unchanged) for the block, then restored, so an
    in-process caller (a study, a test) keeps its own setting."""
    if not threads:
        yield
        return
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)

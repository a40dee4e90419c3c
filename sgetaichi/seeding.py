"""One formula for the random streams derived from a run's seed.

Every draw that must repeat exactly (a resumed run, another rank, the same epoch) comes
from its own ``torch.Generator`` seeded by :func:`stream_seed`: ``seed * multiplier +
counter``, where the counter is what advances (the epoch, the sample index, the call) and
the multiplier, a prime, keeps one stream's seeds apart from another's. A stream with two
counters nests the formula (``stream_seed(stream_seed(seed, epoch, 7919), index)``).
Changing a multiplier changes every draw of that stream, and so the runs that used it.
"""
from __future__ import annotations

MULTIPLIER = 1_000_003   # the default prime


def stream_seed(seed, counter, multiplier: int = MULTIPLIER) -> int:
    """``int(seed) * multiplier + int(counter)``: the seed of draw ``counter`` of a stream."""
    return int(seed) * int(multiplier) + int(counter)


def generator(seed, counter, multiplier: int = MULTIPLIER):
    """A CPU ``torch.Generator`` seeded with :func:`stream_seed` ``(seed, counter, multiplier)``."""
    import torch

    return torch.Generator().manual_seed(stream_seed(seed, counter, multiplier))


__all__ = ["MULTIPLIER", "stream_seed", "generator"]

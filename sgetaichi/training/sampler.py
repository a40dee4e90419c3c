"""A resumable, rank-sharded shuffling sampler.

Like ``DistributedSampler`` but the order of an epoch is a pure function of
(seed, epoch), it can start part-way into an epoch (resume), and it exposes the
order so that a checkpoint can store it.
"""
from __future__ import annotations

import torch
from torch.utils.data import Sampler

from sgetaichi import seeding


def epoch_order(n: int, seed: int, epoch: int, shuffle: bool = True) -> list[int]:
    """Permutation of range(n) for ``epoch`` (the same on every rank)."""
    if not shuffle:
        return list(range(n))
    g = seeding.generator(seed, epoch)
    return torch.randperm(n, generator=g).tolist()


class ResumableSampler(Sampler):
    """Indices of this rank's shard of one epoch, from ``start`` (in this rank's samples).

    The epoch's global order is cut to a multiple of ``world_size`` (dropping the tail)
    so that every rank gets the same number of samples and DDP steps stay in lock-step.

    Args:
        n: dataset length.
        seed: base seed of the shuffle.
        rank, world_size: this process's place in the job.
        shuffle: random order per epoch (else 0..n-1).
    """

    def __init__(self, n: int, seed: int = 0, rank: int = 0, world_size: int = 1, shuffle: bool = True):
        if n < world_size:
            raise ValueError(f"dataset of {n} samples cannot be split across {world_size} ranks")
        self.n, self.seed, self.rank, self.world_size, self.shuffle = n, seed, rank, world_size, shuffle
        self.epoch = 0
        self.start = 0
        self.order: list[int] = []
        self.set_epoch(0)

    def set_epoch(self, epoch: int, start: int = 0, order: list[int] | None = None) -> None:
        """Select the epoch; ``start`` skips this rank's first samples; ``order`` forces the global order."""
        self.epoch = int(epoch)
        self.order = list(order) if order is not None else epoch_order(self.n, self.seed, epoch, self.shuffle)
        if sorted(self.order) != list(range(self.n)):
            raise ValueError("sampler order is not a permutation of the dataset (did the dataset change?)")
        self.start = int(start)

    def shard(self) -> list[int]:
        per_rank = self.n // self.world_size
        full = self.order[: per_rank * self.world_size]
        return full[self.rank::self.world_size]

    def __len__(self) -> int:
        return max(self.n // self.world_size - self.start, 0)

    def __iter__(self):
        return iter(self.shard()[self.start:])

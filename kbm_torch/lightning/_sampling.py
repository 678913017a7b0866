"""Map-style training data split over processes without repeating a sample.

torch's ``DistributedSampler`` (which Lightning injects under DDP) pads a data set whose size is not
divisible by the number of processes with repeated samples, so summed statistics count those samples
twice and a DDP fit differs from a one-process fit. Here the data set is cut into the batches of a
one-process run and the batches are dealt out round-robin; every process gets the same number of
batches (the last ones may be short or empty, as :class:`~kbm_torch.lightning.data.StreamingRobotDataset`
does), because DDP synchronises the processes at every step.
"""

from __future__ import annotations

import math

import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler


class UnpaddedBatchSampler(DistributedSampler):
    """Yields this process's batches of indices: batch ``k`` of the one-process order goes to rank
    ``k mod world``. No index repeats; the union over ranks is the whole data set.

    It subclasses ``DistributedSampler`` so that Lightning (``use_distributed_sampler=True``) keeps it
    instead of wrapping it in a padding sampler. Use it as the ``sampler`` of a ``DataLoader`` with
    ``batch_size=None`` over a data set indexable by a list (e.g. ``TensorDataset``).

    Args:
        dataset: a sized map-style data set.
        batch_size: indices per batch (>= 1).
        rank, world: this process and the number of processes.
        shuffle: permute the indices (the same permutation on every rank) from ``seed + epoch``.
        seed: see ``shuffle``.
    """

    def __init__(
        self, dataset: Dataset, batch_size: int, *, rank: int = 0, world: int = 1, shuffle: bool = False, seed: int = 0
    ):
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"expected batch_size as an int >= 1, got {batch_size!r}")
        super().__init__(dataset, num_replicas=world, rank=rank, shuffle=shuffle, seed=seed, drop_last=False)
        self.batch_size = batch_size
        self.size = len(dataset)

    def __len__(self) -> int:
        return math.ceil(math.ceil(self.size / self.batch_size) / self.num_replicas)

    def __iter__(self):
        if self.shuffle:
            order = torch.randperm(self.size, generator=torch.Generator().manual_seed(self.seed + self.epoch))
        else:
            order = torch.arange(self.size)
        for k in range(self.rank, len(self) * self.num_replicas, self.num_replicas):
            yield order[k * self.batch_size : (k + 1) * self.batch_size].tolist()  # [] past the end: padding


def training_loader(
    dataset: Dataset, batch_size: int, trainer=None, *, shuffle: bool = False, seed: int = 0
) -> DataLoader:
    """A ``DataLoader`` of whole batches for ``trainer``'s process (one process without a trainer).

    Args:
        dataset: indexable by a list of indices (``TensorDataset``), returning batched tensors.
        batch_size: samples per batch.
        trainer: a Lightning trainer (its ``global_rank`` / ``world_size``) or None.
        shuffle, seed: see :class:`UnpaddedBatchSampler`.
    """
    rank = trainer.global_rank if trainer is not None else 0
    world = trainer.world_size if trainer is not None else 1
    sampler = UnpaddedBatchSampler(dataset, batch_size, rank=rank, world=world, shuffle=shuffle, seed=seed)
    return DataLoader(dataset, sampler=sampler, batch_size=None)

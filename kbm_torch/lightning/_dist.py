"""Process-group helpers for DDP runs: teardown, and merging what each process accumulated."""

from __future__ import annotations

import torch
import torch.distributed as dist

from ..solvers import NormalEquations, StreamingQR
from ..solvers.streaming_qr import merge_gathered


def close_process_group() -> None:
    """Destroy the default process group, if any, after a barrier.

    Lightning leaves the gloo process group alive at exit; its background threads then sometimes
    make the interpreter abort while shutting down ("terminate called without an active exception",
    SIGABRT) after all the work is done. Call this at the end of a DDP script.
    """
    if dist.is_available() and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def merge_statistics(
    trainer, stats: NormalEquations | StreamingQR | None, shape: tuple[int, int], solver: str, device
) -> NormalEquations | StreamingQR:
    """The statistics of all processes together (collective: every process must call it).

    Args:
        trainer: the Lightning trainer (its ``world_size`` and ``strategy``).
        stats: this process's accumulator, or None when it saw no sample.
        shape: ``(n_features, n_outputs)`` of an empty accumulator.
        solver: ``"qr"`` (a :class:`~kbm_torch.solvers.StreamingQR` factor: factors do not sum, so
            they are all-gathered and refactorised) or ``"normal"`` (normal equations, summed by
            ``all_reduce``).
        device: of an empty accumulator.

    Returns:
        One accumulator over the samples of every process (``stats`` itself on one process).
    """
    if solver == "qr":
        stats = stats or StreamingQR(*shape, device=device)
        if trainer.world_size == 1:
            return stats
        factors, counts = (trainer.strategy.all_gather(t) for t in stats.tensors())
        return merge_gathered(factors, counts, stats.n_features)
    stats = stats or NormalEquations(*shape, device=device)
    if trainer.world_size == 1:
        return stats
    reduced = [trainer.strategy.reduce(t.clone(), reduce_op="sum") for t in stats.tensors()]
    return NormalEquations(*shape, dtype=stats.gram.dtype, device=stats.gram.device).load_tensors(reduced)


def gather_rows(trainer, rows: torch.Tensor) -> torch.Tensor:
    """All processes' ``(n_r, k)`` rows concatenated, rank 0's first (collective; ``n_r`` may differ).

    Each process pads its rows to the largest ``n_r`` for ``all_gather`` and the padding is cut off.
    """
    if trainer.world_size == 1:
        return rows
    n = torch.tensor([rows.shape[0]], device=rows.device)
    counts = trainer.strategy.all_gather(n).reshape(-1).tolist()
    padded = rows.new_zeros(max(counts), rows.shape[1])
    padded[: rows.shape[0]] = rows
    gathered = trainer.strategy.all_gather(padded)  # (world, max, k)
    return torch.cat([gathered[r, :c] for r, c in enumerate(counts)])

"""Train/test protocol for time-ordered dynamics data: contiguous blocks or whole trajectories, and nMSE.

Neighbouring rows of a recording are near duplicates, so a random row split puts copies of the test
rows into the training set. Here the test set is made of a few contiguous blocks (optionally with a
gap of rows removed from training on each side), or, where the data has several trajectories, of
whole trajectories.
"""

from __future__ import annotations

import torch

from ..metrics import nmse  # noqa: F401 - re-exported: the protocol's error measure (population variance)
from ._types import DynamicsData


def _check_fraction(f, name: str) -> float:
    if not (isinstance(f, (int, float)) and 0 < f < 1):
        raise ValueError(f"expected {name} strictly between 0 and 1, got {f!r}")
    return float(f)


def _check_int(x, name: str, minimum: int) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or x < minimum:
        raise ValueError(f"expected {name} as an int >= {minimum}, got {x!r}")
    return x


def block_split(n: int, *, test_fraction: float = 0.2, n_blocks: int = 5, gap: int = 0, seed: int = 0):
    """Positions ``0..n-1`` split into ``n_blocks`` contiguous test blocks and the rest for training.

    The range is cut into ``n_blocks`` equal segments and one test block of
    ``round(test_fraction * n / n_blocks)`` rows is placed at a random offset inside each segment, so
    the blocks spread over the whole recording and never touch each other. ``gap`` rows on each side
    of every test block are left out of training too.

    Args:
        n: number of rows.
        test_fraction: share of the rows in the test blocks.
        n_blocks: number of test blocks.
        gap: rows dropped from training on each side of each test block (>= 0).
        seed: for the block offsets.

    Returns:
        ``(train, test)``: sorted ``(n_train,)`` and ``(n_test,)`` int64 positions, disjoint.
    """
    n = _check_int(n, "n", 2)
    test_fraction = _check_fraction(test_fraction, "test_fraction")
    n_blocks = _check_int(n_blocks, "n_blocks", 1)
    gap = _check_int(gap, "gap", 0)
    seg = n // n_blocks
    size = max(1, round(test_fraction * n / n_blocks))
    if size + 2 * gap >= seg:
        raise ValueError(
            f"{n_blocks} test blocks of {size} rows with a gap of {gap} do not fit into {n} rows "
            f"(segments of {seg}); use fewer blocks, a smaller test_fraction or a smaller gap"
        )
    g = torch.Generator().manual_seed(seed)
    role = torch.zeros(n, dtype=torch.int8)  # 0 train, 1 test, 2 gap
    for b in range(n_blocks):
        start = b * seg + gap + int(torch.randint(0, seg - size - 2 * gap + 1, (1,), generator=g))
        role[max(0, start - gap) : start] = 2
        role[start + size : start + size + gap] = 2
        role[start : start + size] = 1
    pos = torch.arange(n)
    return pos[role == 0], pos[role == 1]


def trajectory_split(trajectory: torch.Tensor, *, test_fraction: float = 0.2, seed: int = 0):
    """Hold out whole trajectories: ``max(1, round(test_fraction * k))`` of the ``k`` ids, drawn at random.

    Args:
        trajectory: ``(n,)`` trajectory id per row (at least two distinct ids).
        test_fraction: share of the trajectories held out.
        seed: for the draw.

    Returns:
        ``(train, test)``: sorted int64 row indices; no trajectory has rows in both.
    """
    test_fraction = _check_fraction(test_fraction, "test_fraction")
    ids = torch.unique(trajectory)
    if ids.numel() < 2:
        raise ValueError(f"a trajectory split needs at least two trajectories, got {ids.numel()}; use block_split")
    k = min(ids.numel() - 1, max(1, round(test_fraction * ids.numel())))
    g = torch.Generator().manual_seed(seed)
    held = ids[torch.randperm(ids.numel(), generator=g)[:k]]
    is_test = torch.isin(trajectory, held.to(trajectory.device))
    rows = torch.arange(trajectory.shape[0], device=trajectory.device)
    return rows[~is_test], rows[is_test]


def contiguous_split(data, *, test_fraction: float = 0.2, n_blocks: int = 5, gap: int = 0, seed: int = 0, rows=None):
    """The project's train/test split of a dynamics data set.

    With several trajectories (KUKA, Baxter) whole trajectories are held out
    (:func:`trajectory_split`; ``n_blocks`` and ``gap`` are not used); with one recording (SARCOS,
    UR10) the test set is ``n_blocks`` contiguous blocks (:func:`block_split`).

    Args:
        data: a :class:`DynamicsData`, or an int number of rows (one recording).
        test_fraction, n_blocks, gap, seed: see :func:`block_split` / :func:`trajectory_split`.
        rows: optional ``(m,)`` int64 row indices to split instead of all rows (e.g. a training set,
            to carve a validation part out of it); blocks are contiguous in this order.

    Returns:
        ``(train, test)``: disjoint int64 row indices into ``data``.
    """
    if isinstance(data, DynamicsData):
        trajectory = data.trajectory.cpu()
    elif isinstance(data, int) and not isinstance(data, bool):
        trajectory = torch.zeros(data, dtype=torch.int64)
    else:
        raise TypeError(f"expected a DynamicsData or an int number of rows, got {type(data).__name__}")
    if rows is None:
        rows = torch.arange(trajectory.shape[0])
    else:
        rows = torch.as_tensor(rows).cpu()
        if rows.dtype != torch.int64 or rows.ndim != 1:
            raise TypeError(f"expected rows as a 1-D int64 tensor, got {rows.dtype} {tuple(rows.shape)}")
    sub = trajectory[rows]
    if torch.unique(sub).numel() > 1:
        tr, te = trajectory_split(sub, test_fraction=test_fraction, seed=seed)
    else:
        tr, te = block_split(rows.shape[0], test_fraction=test_fraction, n_blocks=n_blocks, gap=gap, seed=seed)
    return rows[tr], rows[te]

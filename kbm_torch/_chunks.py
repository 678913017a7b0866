"""One bounded-memory chunking policy for every row-wise evaluation (prediction, basis rows, kernels).

A chunk holds at most :data:`CHUNK_ELEMENTS` intermediate elements (64 MiB of float64). Callers say
how many elements one row needs; :func:`chunk_rows` turns that into a row count, :func:`row_slices`
walks a batch and :func:`map_rows` evaluates a row-wise function chunk by chunk.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import torch

CHUNK_ELEMENTS = 2**23


def chunk_rows(per_row: int, *, elements: int = CHUNK_ELEMENTS) -> int:
    """Rows per chunk so that ``rows * per_row <= elements`` (at least one row)."""
    return max(1, int(elements) // max(int(per_row), 1))


def row_slices(n: int, per_row: int, *, elements: int = CHUNK_ELEMENTS) -> Iterator[slice]:
    """Consecutive slices covering ``range(n)``, each of at most :func:`chunk_rows` rows."""
    step = chunk_rows(per_row, elements=elements)
    for start in range(0, n, step):
        yield slice(start, min(start + step, n))


def map_rows(
    fn: Callable[..., torch.Tensor],
    *tensors: torch.Tensor,
    per_row: int,
    empty: torch.Tensor,
    elements: int = CHUNK_ELEMENTS,
) -> torch.Tensor:
    """``torch.cat([fn(*(t[s] for t in tensors)) for s in row_slices(...)])``.

    Args:
        fn: a row-wise function of the chunks of ``tensors`` (all with the same leading size).
        per_row: intermediate elements ``fn`` needs per row.
        empty: the result for zero rows (its trailing shape, dtype and device).

    A batch that fits one chunk is evaluated with one call and no copy. So is every batch while
    ``torch.compile`` / ``torch.export`` trace (``torch.compiler.is_compiling()``) or when its size is
    symbolic: branching on the size would put a guard on the batch size into the graph (a recompile
    per size above the chunk size, a constraint violation for a dynamic export), so a traced program
    evaluates its batch in one piece, without the memory bound of eager mode.
    """
    n = tensors[0].shape[0]
    if torch.compiler.is_compiling() or isinstance(n, torch.SymInt):
        return fn(*tensors)
    if n == 0:
        return empty
    if n <= chunk_rows(per_row, elements=elements):
        return fn(*tensors)
    return torch.cat([fn(*(t[s] for t in tensors)) for s in row_slices(n, per_row, elements=elements)])

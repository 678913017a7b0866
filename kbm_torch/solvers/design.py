"""Design rows of a tensor-product model, streamed chunk by chunk from the samples.

The design row of a sample is ``kron_j U_j phi_j(theta_j)``: per-joint basis values ``phi_j``
(revolute ``(1, cos, sin)``, prismatic, ...: the model's business, passed in as ``joint_basis``),
mapped by per-joint coordinate maps ``U_j`` ``(dof, k, k)`` and multiplied out
(:func:`~kbm_torch.basis.tensor_product_rows`). Solvers never materialise the ``(n, k**dof)``
design: they walk it in chunks of bounded size (:mod:`kbm_torch._chunks`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, TypeVar

import torch

from .._chunks import CHUNK_ELEMENTS, chunk_rows, row_slices
from ..basis.tensor import tensor_product_rows

if TYPE_CHECKING:
    from .normal_equations import NormalEquations
    from .streaming_qr import StreamingQR

_Stats = TypeVar("_Stats", bound="NormalEquations | StreamingQR")

# (theta (m, dof), maps (dof, k, k)) -> per-joint basis values (m, dof, k)
JointBasis = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
Chunks = Iterator[tuple[torch.Tensor, torch.Tensor]]


@dataclass
class TensorDesign:
    """Samples ``(theta, x)`` of a tensor-product model and how to build their design rows.

    Attributes:
        theta: ``(n, dof)`` joint values, in the dtype the rows are wanted in.
        x: ``(n, out)`` targets.
        joint_basis: per-joint basis values under coordinate maps (e.g. ``KBM._joint_basis``).
        n_features: ``P = k**dof``, the width of a row.
        elements: bound on the elements of one chunk of rows.
    """

    theta: torch.Tensor
    x: torch.Tensor
    joint_basis: JointBasis
    n_features: int
    elements: int = CHUNK_ELEMENTS

    @property
    def n(self) -> int:
        return self.theta.shape[0]

    def rows(self, maps: torch.Tensor, part: slice = slice(None)) -> torch.Tensor:
        """Design rows ``(m, P)`` of the samples ``part`` in the coordinates ``maps`` ``(dof, k, k)``."""
        return tensor_product_rows(self.joint_basis(self.theta[part], maps))

    def slices(self) -> Iterator[slice]:
        return row_slices(self.n, self.n_features, elements=self.elements)

    def chunks(self, maps: torch.Tensor) -> Chunks:
        """``(rows (m, P), x (m, out))`` chunk by chunk, in sample order."""
        for part in self.slices():
            yield self.rows(maps, part), self.x[part]

    def passes(self, maps: torch.Tensor) -> Callable[[], Chunks]:
        """:meth:`chunks` for repeated passes; samples that fit one chunk get their rows built once
        (the rows dominate the cost of a pass)."""
        if self.n <= chunk_rows(self.n_features, elements=self.elements):
            rows, x = self.rows(maps), self.x

            def one_chunk() -> Chunks:
                yield rows, x

            return one_chunk
        return lambda: self.chunks(maps)

    def accumulate(self, maps: torch.Tensor, stats: _Stats) -> _Stats:
        """Add every row to ``stats`` (:class:`~kbm_torch.solvers.NormalEquations` or
        :class:`~kbm_torch.solvers.StreamingQR`); returns ``stats``."""
        for rows, x in self.chunks(maps):
            stats.update(rows, x)
        return stats

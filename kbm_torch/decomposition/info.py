"""What the learning of a decomposition did: small result records for experiments and logs."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class IndependentFitInfo:
    """Result of :meth:`ComposedKBM.fit_independent` (thesis Alg. 14/15).

    Attributes:
        counts: samples per part; ``n_samples = 1 + sum(counts)`` poses were used (one at the reference).
        reference: ``(dof,)`` reference configuration.
        reference_pose: ``(4, 4)`` measured pose at the reference, ``k(theta~)``.
        position_error: ``(m,)`` max position error of each part on its own training targets.
        rotation_error: ``(m,)`` max rotation error (radians) of each part on its targets.
    """

    counts: tuple[int, ...]
    reference: torch.Tensor
    reference_pose: torch.Tensor
    position_error: torch.Tensor
    rotation_error: torch.Tensor

    @property
    def n_samples(self) -> int:
        return 1 + sum(self.counts)


@dataclass
class ConcurrentFitInfo:
    """Result of one :meth:`ComposedKBM.partial_fit` call (thesis Alg. 16).

    The errors are those of the composite *before* each sample's update (prequential: a learning
    curve over the samples, as in thesis Fig. 6.15-6.17).

    Attributes:
        parts: indices of the parts that learned.
        shares: the share of the error each of them absorbed (sums to 1), or ``"auto"`` (per sample).
        lr: step size handed to the sub-models.
        position_error: ``(n,)`` position error per sample before its update.
        rotation_error: ``(n,)`` rotation error (radians) per sample before its update.
    """

    parts: tuple[int, ...]
    shares: tuple[float, ...]
    lr: float
    position_error: torch.Tensor
    rotation_error: torch.Tensor

    @property
    def n_samples(self) -> int:
        return int(self.position_error.shape[0])

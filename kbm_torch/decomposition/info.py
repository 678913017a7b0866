"""What the learning of a decomposition did: small result records for experiments and logs."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..exceptions import FitStatus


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
        rotation_error: ``(n,)`` rotation error (radians) per sample before its update; NaN when the
            targets are positions (they do not observe the orientation).
        targets: ``"poses"`` or ``"positions"``, what the samples measured.
    """

    parts: tuple[int, ...]
    shares: tuple[float, ...]
    lr: float
    position_error: torch.Tensor
    rotation_error: torch.Tensor
    targets: str = "poses"

    @property
    def n_samples(self) -> int:
        return int(self.position_error.shape[0])


@dataclass
class PositionFitInfo:
    """Result of :meth:`ComposedKBM.fit_positions` (alternating least squares from positions).

    Attributes:
        parts: indices of the parts that learned.
        ridge: the penalty on each block step's change (towards the current coefficients).
        n_samples: the measured positions.
        n_iter: sweeps over the learning parts.
        loss_history: ``(n_iter + 1,)`` mean squared end-point error of the affine chain (the quantity the
            block steps minimise, :mod:`kbm_torch.decomposition.positions`), at the start and after
            each sweep; non-increasing.
        status: :attr:`FitStatus.CONVERGED` (the relative decrease of the loss fell below ``tol``) or
            :attr:`FitStatus.MAX_ITERATIONS` (a :class:`~kbm_torch.exceptions.ConvergenceWarning` was issued).
        position_error: ``(n,)`` end-point error of the fitted model (its :meth:`~ComposedKBM.position`,
            rotations projected onto SO(3)) on the training samples, after the final step that refits the
            last part's translation against the projected chain.
    """

    parts: tuple[int, ...]
    ridge: float
    n_samples: int
    n_iter: int
    loss_history: torch.Tensor
    status: FitStatus
    position_error: torch.Tensor

    @property
    def loss(self) -> float:
        """The final mean squared end-point error of the affine chain (the alternating sweeps' loss)."""
        return float(self.loss_history[-1])

    @property
    def projected_loss(self) -> float:
        """The returned model's mean squared training end-point error (rotations projected onto SO(3), what
        :meth:`~ComposedKBM.position` predicts); above :attr:`loss` where the raw rotations are no rotations."""
        return float(self.position_error.pow(2).mean())

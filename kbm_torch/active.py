"""Active exploration: where should the robot move next to learn its body fastest?

Uses the posterior of a Bayesian KBM (``fit(method="bayes")`` or ``set_prior``). Candidates are drawn
uniformly within the joint limits; the next configuration is the one whose observation would remove
the most predictive variance (largest ``sum_o var_o(theta) / noise_o^2``, the information gain of a
linear-Gaussian model). For a batch, the choice is greedy: after each pick the posterior covariance is
updated as if that configuration had been observed (no target needed), so the batch spreads out.
"""

from __future__ import annotations

import torch

from .data import sample_uniform


@torch.no_grad()
def propose_next(
    model, n: int, low, high, *, n_candidates: int = 2000, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Propose ``n`` joint configurations within ``[low, high]`` to observe next.

    Args:
        model: a :class:`~kbm_torch.KBM` with a posterior.
        n: number of configurations.
        low, high: ``(dof,)`` joint limits (e.g. ``robot.joint_limits[:, 0]``, ``[:, 1]``).
        n_candidates: size of the random candidate pool (``n <= n_candidates``).
        generator: for the candidate pool.

    Returns:
        ``(n, dof)`` configurations, in the order they were picked.

    Example:
        >>> import torch
        >>> from kbm_torch import KBM
        >>> from kbm_torch.active import propose_next
        >>> from kbm_torch.robots import thesis_arm
        >>> arm = thesis_arm(2, dtype=torch.float64)
        >>> gen = torch.Generator().manual_seed(0)
        >>> theta = 0.5 * (2 * torch.rand(20, 2, generator=gen, dtype=torch.float64) - 1)  # +-0.5 rad
        >>> model = KBM(2, 3, dtype=torch.float64).fit(theta, arm.position(theta), method="bayes")
        >>> low, high = arm.joint_limits[:, 0], arm.joint_limits[:, 1]
        >>> proposed = propose_next(model, 4, low, high, generator=gen)  # the most uncertain candidates
        >>> proposed.shape, bool((proposed.abs() > 0.5).any())
        (torch.Size([4, 2]), True)
    """
    if not getattr(model, "has_posterior", False):
        raise RuntimeError("propose_next needs a Bayesian KBM: fit(method='bayes') or set_prior() first")
    if not (0 < n <= n_candidates):
        raise ValueError(f"need 0 < n <= n_candidates, got n={n}, n_candidates={n_candidates}")
    cp = model.control_points
    cand = sample_uniform(n_candidates, low, high, generator=generator, dtype=cp.dtype, device=cp.device)
    rows = model._trig_rows(cand)  # (c, P): the posterior's coordinates, (1, cos, sin) / (1, s, s^2) per joint
    cov = model.posterior_cov.clone()  # (out, P, P)
    noise_var = model.noise_std**2  # (out,)
    proj = torch.einsum("cp,opq->ocq", rows, cov)  # (out, c, P): S_o t_c
    var = (proj * rows).sum(-1)  # (out, c)
    picked = []
    for _ in range(n):
        gain = (var / noise_var[:, None]).sum(0)
        if picked:
            gain[torch.tensor(picked, device=gain.device)] = -float("inf")
        k = int(gain.argmax())
        picked.append(k)
        u = proj[:, k]  # (out, P): S t_k
        denom = noise_var + var[:, k]  # (out,)
        cross = u @ rows.T  # (out, c): t_c^T S t_k
        var = (var - cross**2 / denom[:, None]).clamp_min(0)
        proj = proj - cross[:, :, None] * (u / denom[:, None])[:, None, :]
    return cand[torch.tensor(picked, device=cand.device)]

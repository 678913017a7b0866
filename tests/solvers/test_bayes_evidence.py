"""The log evidence of nearly noiseless data (solvers/bayes.py): the plain formula subtracts two numbers
~sq / noise^2 (~1e14 at the noise floor) and its rounding (~0.05 nats) swamps the optimiser's
tolerance and the gradient, which made KBM.fit(method="bayes") depend on the targets' units at the
1e-3 level (test_reliability_kbm case 11). Evaluated from a reference point, differences of the
evidence are exact to rounding: checked against 60-digit arithmetic (mpmath)."""

import pytest
import torch

from kbm_torch import basis
from kbm_torch.robots import thesis_arm
from kbm_torch.solvers import BayesHyper, NormalEquations, log_evidence
from kbm_torch.solvers.bayes import evidence_reference, prior_shape

F64 = torch.float64


def noiseless_statistics(dof=2, n=40):
    g = torch.Generator().manual_seed(5)
    theta = (torch.rand(n, dof, generator=g, dtype=F64) * 2 - 1) * 0.75
    x = thesis_arm(dof, dtype=F64).position(theta)
    x = x / x.pow(2).mean(0).sqrt()  # units of each output's RMS, as fit_posterior works
    return NormalEquations(3**dof, 3).update(basis.tensor_product_rows(basis.trig_features(theta)), x)


def mp_log_evidence(stats, hyper, mpmath):
    """The same formula in 60-digit arithmetic (the statistics taken as exact)."""
    mpmath.mp.dps = 60
    g = mpmath.matrix(stats.gram.tolist())
    p = stats.n_features
    shape = prior_shape(hyper.ratio).tolist()
    total = mpmath.mpf(0)
    for o in range(stats.n_outputs):
        s, nz = mpmath.mpf(float(hyper.scale[o])), mpmath.mpf(float(hyper.noise[o]))
        a = g / nz**2
        for i in range(p):
            a[i, i] += 1 / (s * mpmath.mpf(shape[i]))
        h = mpmath.matrix(stats.moment[:, o].tolist())
        quad = mpmath.mpf(float(stats.sq[o])) / nz**2 - (h.T * mpmath.lu_solve(a, h))[0] / nz**4
        logdet_prior = p * mpmath.log(s) + sum(mpmath.log(mpmath.mpf(v)) for v in shape)
        total += (
            -(quad + mpmath.log(mpmath.det(a)) + logdet_prior + stats.count * mpmath.log(2 * mpmath.pi * nz**2)) / 2
        )
    return total


def test_reference_form_equals_plain_form_where_that_is_accurate():
    stats = noiseless_statistics()
    hyper = BayesHyper(
        torch.tensor([0.7, 1.1], dtype=F64), torch.full((3,), 0.2, dtype=F64), torch.full((3,), 0.05, dtype=F64)
    )  # noise 5% of the RMS: no cancellation
    ref = evidence_reference(stats, BayesHyper(hyper.ratio, hyper.scale, torch.full((3,), 1e-6, dtype=F64)))
    torch.testing.assert_close(
        log_evidence(stats, hyper, reference=ref), log_evidence(stats, hyper), rtol=1e-12, atol=1e-9
    )


def test_evidence_differences_at_the_noise_floor_are_exact():
    mpmath = pytest.importorskip("mpmath")
    stats = noiseless_statistics()
    noise = torch.full((3,), 1e-6, dtype=F64)  # the floor of optimise_evidence in RMS units
    base = BayesHyper(torch.tensor([0.7, 1.1], dtype=F64), torch.full((3,), 0.2, dtype=F64), noise)
    other = BayesHyper(base.ratio * (1 + 1e-6), base.scale, noise * (1 + 1e-6))
    ref = evidence_reference(stats, base)
    exact = float(mp_log_evidence(stats, other, mpmath) - mp_log_evidence(stats, base, mpmath))
    with_ref = float(log_evidence(stats, other, reference=ref).sum() - log_evidence(stats, base, reference=ref).sum())
    plain = float(log_evidence(stats, other).sum() - log_evidence(stats, base).sum())
    # L-BFGS stops on changes below 1e-2 nats and needs gradients: the evaluation must be far finer
    assert abs(with_ref - exact) < 1e-6, (with_ref, exact)
    print(
        f"difference {exact:.3e} nats: with reference off by {abs(with_ref - exact):.1e}, plain by {abs(plain - exact):.1e}"
    )


def test_reference_is_none_when_not_positive_definite():
    stats = noiseless_statistics()
    stats.gram = -stats.gram.abs()
    hyper = BayesHyper(torch.ones(2, dtype=F64), torch.ones(3, dtype=F64), torch.full((3,), 1e-6, dtype=F64))
    assert evidence_reference(stats, hyper) is None

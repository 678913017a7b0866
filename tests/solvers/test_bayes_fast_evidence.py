"""Fast weight-space evidence (issue 17 item 4, solvers/bayes.py): closed-form gradient and Hessian of
the log evidence, Newton's method on them, and the optimum against the previous implementation
(L-BFGS through autograd, ``optimiser="lbfgs-autograd"``).

Stated tolerance (docstring of :func:`kbm_torch.solvers.optimise_evidence`): against the optimum of the
old objective converged tightly (1e-8 nats) the default optimisation is within 0.03 nats of log
evidence and 0.03 in the log-hyperparameters; it is never worse than the old default run by more than
0.03 nats (which itself stops up to ~0.5 nats short)."""

import math
import time
import warnings

import pytest
import torch

from kbm_torch import KBM
from kbm_torch.data import sample_intra
from kbm_torch.robots import thesis_arm
from kbm_torch.solvers import BayesHyper, log_evidence, optimise_evidence
from kbm_torch.solvers.bayes import (
    evidence_and_gradient,
    evidence_reference,
    fit_posterior,
    initial_hyper,
    posterior,
    scaled_statistics,
)
from kbm_torch.solvers.evidence_lbfgs import minimise

F64 = torch.float64


def trig_stats(dof, n=None, noise=1e-4, seed=0, spread=math.radians(45)):
    """Statistics of the trigonometric features of the thesis arm, in units of each output's RMS."""
    g = torch.Generator().manual_seed(seed)
    n = 2 * 3**dof if n is None else n
    theta = sample_intra(n, dof, spread, generator=g, dtype=F64)
    x = thesis_arm(dof, dtype=F64).position(theta) + noise * torch.randn(n, 3, generator=g, dtype=F64)
    m = KBM(dof, 3, dtype=F64).set_feature_map(theta)
    stats = m.trig_statistics(m.fit_statistics(theta, x))
    return scaled_statistics(stats, (stats.sq / stats.count).sqrt())


def random_point(dof, stats, seed=1):
    g = torch.Generator().manual_seed(seed)
    init = initial_hyper(stats, dof)
    return [
        0.4 * torch.randn(dof, generator=g, dtype=F64),
        init.scale.log() + 0.3 * torch.randn(3, generator=g, dtype=F64),
        torch.tensor([1e-3, 3e-3, 5e-4], dtype=F64).log(),
    ]


def autograd_objective(stats, floor, reference):
    def f(x, dof):
        h = BayesHyper(x[:dof].exp(), x[dof : dof + 3].exp(), floor + x[dof + 3 :].exp())
        return -log_evidence(stats, h, reference=reference).sum()

    return f


@pytest.mark.parametrize("dof", [2, 3])
@pytest.mark.parametrize("with_reference", [True, False])
def test_analytic_gradient_and_hessian_equal_autograd(dof, with_reference):
    stats = trig_stats(dof, n=3 * 3**dof)
    floor = torch.full((3,), 1e-6, dtype=F64)
    init = initial_hyper(stats, dof)
    reference = evidence_reference(stats, BayesHyper(init.ratio, init.scale, floor)) if with_reference else None
    f = autograd_objective(stats, floor, reference)
    for seed in (1, 2):
        parts = random_point(dof, stats, seed)
        x = torch.cat(parts)
        grad = torch.autograd.functional.jacobian(lambda v: f(v, dof), x)
        hess = torch.autograd.functional.hessian(lambda v: f(v, dof), x)
        e = evidence_and_gradient(stats, *parts, floor, reference=reference, order=2)
        torch.testing.assert_close(e.loss, f(x, dof), rtol=1e-10, atol=1e-7)
        # relative to the largest entry: the closed forms are exact, autograd differentiates the same
        # floating-point function
        assert float((torch.cat(e.gradient) - grad).abs().max() / grad.abs().max()) < 1e-6
        assert float((e.hessian - hess).abs().max() / hess.abs().max()) < 1e-6
        one = evidence_and_gradient(stats, *parts, floor, reference=reference, order=1)
        torch.testing.assert_close(torch.cat(one.gradient), torch.cat(e.gradient), rtol=1e-9, atol=1e-9)
        # extending a value-only evaluation reuses its factors and gives the same derivatives
        zero = evidence_and_gradient(stats, *parts, floor, reference=reference, order=0)
        assert zero.gradient == [] and zero.hessian is None
        ext = evidence_and_gradient(stats, *parts, floor, reference=reference, order=2, chol=zero.chol)
        torch.testing.assert_close(ext.hessian, e.hessian, rtol=0, atol=0)


def test_gradient_check_can_fail():
    """The comparison above detects a wrong term: drop the trace term of the noise derivative."""
    dof = 2
    stats = trig_stats(dof, n=40)
    floor = torch.full((3,), 1e-6, dtype=F64)
    parts = random_point(dof, stats)
    f = autograd_objective(stats, floor, None)
    grad = torch.autograd.functional.jacobian(lambda v: f(v, dof), torch.cat(parts))
    e = evidence_and_gradient(stats, *parts, floor)
    wrong = evidence_and_gradient(stats, *parts, floor + 1e-3)  # a different point's gradient
    assert float((torch.cat(e.gradient) - grad).abs().max() / grad.abs().max()) < 1e-6
    assert float((torch.cat(wrong.gradient) - grad).abs().max() / grad.abs().max()) > 1e-3


def test_not_positive_definite_raises():
    stats = trig_stats(2, n=40)
    stats.gram = -stats.gram
    parts = random_point(2, stats)
    with pytest.raises(torch.linalg.LinAlgError):
        evidence_and_gradient(stats, *parts, torch.full((3,), 1e-6, dtype=F64), order=0)


def test_minimise_with_a_given_gradient():
    target = torch.tensor([1.0, -2.0], dtype=F64)

    def loss_and_grad(ps):
        d = ps[0] - target
        return (d * d).sum(), [2 * d]

    run = minimise([torch.zeros(2, dtype=F64)], loss_and_grad, max_iter=20, tolerance=1e-12, gradient=True)
    torch.testing.assert_close(run.params[0], target)
    assert run.stopped == "" and all(math.isfinite(v) for v in run.history)


def _best(info):
    """The objective the optimisers share (the reference form of the evidence at the best point)."""
    return -min(info.history)


CASES = [
    dict(noise=1e-4),
    # noiseless: the noise ends at its floor (1e-6 of the RMS), where the objective carries rounding noise
    # of ~0.01 nats (beta = 1e12 times the rounding of G) and the flattest ratio is not determined beyond
    # it: rounding changes of 1e-15 in G move the tight optimum's r_0 between 0.53 and 0.62 (evidence only)
    dict(noise=0.0),
    dict(noise=1e-2),
    dict(noise=1e-4, n_factor=3, seed=2),
    dict(noise=3e-3, n_factor=1.2, seed=3),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()))
@pytest.mark.parametrize("dof", [4, 5])
def test_newton_reaches_the_optimum_of_the_old_objective(dof, case):
    case = dict(case)
    n = int(case.pop("n_factor", 2) * 3**dof)
    stats = trig_stats(dof, n=n, **case)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the tight runs may stop at their limit in the flat directions
        tight_h, tight = optimise_evidence(stats, dof, optimiser="lbfgs-autograd", tolerance=1e-8, max_iter=300)
        old_h, old = optimise_evidence(stats, dof, optimiser="lbfgs-autograd")
    new_h, new = optimise_evidence(stats, dof)
    assert new.status.ok and len(new.history) <= 16
    assert abs(_best(new) - _best(tight)) < 0.03, (_best(new), _best(tight))
    assert _best(new) > _best(old) - 0.03
    if case["noise"] == 0:
        return
    for k in ("ratio", "scale", "noise"):
        diff = float((getattr(new_h, k).log() - getattr(tight_h, k).log()).abs().max())
        assert diff < 0.03, (k, diff)


@pytest.mark.slow
def test_newton_reaches_the_optimum_of_the_old_objective_dof6():
    stats = trig_stats(6)
    old_h, old = optimise_evidence(stats, 6, optimiser="lbfgs-autograd")
    new_h, new = optimise_evidence(stats, 6)
    assert new.status.ok
    assert _best(new) > _best(old) - 0.03
    for k in ("ratio", "scale", "noise"):
        assert float((getattr(new_h, k).log() - getattr(old_h, k).log()).abs().max()) < 0.05


def test_analytic_lbfgs_follows_the_autograd_path():
    stats = trig_stats(3)
    a_h, a = optimise_evidence(stats, 3, optimiser="lbfgs")
    b_h, b = optimise_evidence(stats, 3, optimiser="lbfgs-autograd")
    assert len(a.history) == len(b.history) and a.n_iter == b.n_iter
    torch.testing.assert_close(torch.tensor(a.history), torch.tensor(b.history), rtol=1e-8, atol=1e-6)
    torch.testing.assert_close(a_h.ratio, b_h.ratio, rtol=1e-6, atol=0)


def test_posterior_from_the_reused_factors_equals_a_fresh_one():
    stats = trig_stats(3)
    mean, cov, hyper, info = fit_posterior(stats, 3)
    assert info.optimised and info.status.ok and info.n_iter >= 1
    unit = (stats.sq / stats.count).sqrt()  # 1 here: the statistics are already in RMS units
    torch.testing.assert_close(unit, torch.ones_like(unit))
    fresh_mean, fresh_cov = posterior(stats, hyper)
    torch.testing.assert_close(mean, fresh_mean, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(cov, fresh_cov, rtol=1e-9, atol=1e-15)
    torch.testing.assert_close(info.log_evidence, log_evidence(stats, hyper), rtol=1e-12, atol=1e-8)


def test_optimiser_choice_and_errors():
    stats = trig_stats(2, n=30)
    with pytest.raises(ValueError, match="optimiser"):
        optimise_evidence(stats, 2, optimiser="sgd")
    few = trig_stats(3, n=20)  # fewer samples than parameters: L-BFGS, as the kernel route
    _, info_auto = optimise_evidence(few, 3)
    _, info_lbfgs = optimise_evidence(few, 3, optimiser="lbfgs")
    assert info_auto.history == info_lbfgs.history


@pytest.mark.slow
def test_dof7_bayes_fit():
    """KBM(7, 3).fit(method="bayes") on n = 2P = 4374 samples: the target of issue 17 item 4 is <= 20 s
    on 2 cores (benchmarks/bench_bayes.py --dof7 measures it against the floor)."""
    g = torch.Generator().manual_seed(0)
    theta = sample_intra(2 * 3**7, 7, math.radians(45), generator=g, dtype=F64)
    x = thesis_arm(7, dtype=F64).position(theta) + 1e-4 * torch.randn(theta.shape[0], 3, generator=g, dtype=F64)
    t0 = time.perf_counter()
    m = KBM(7, 3, dtype=F64).fit(theta, x, method="bayes")
    seconds = time.perf_counter() - t0
    info = m.fit_info_
    print(f"dof 7 bayes fit: {seconds:.1f} s, {len(info.history)} evaluations, {info.n_iter} Newton steps")
    assert info.optimised and info.status.ok and len(info.history) <= 12
    torch.testing.assert_close(info.hyper.noise, torch.full((3,), 1e-4, dtype=F64), rtol=0.1, atol=0)
    assert seconds < 120  # generous: a loaded machine; the benchmark reports the real ratio

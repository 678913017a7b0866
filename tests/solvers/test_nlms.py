import torch

from kbm_torch.solvers import nlms_sequence, nlms_step


def test_lr_one_reproduces_sample(gen):
    c = torch.randn(9, 3, generator=gen, dtype=torch.float64)
    phi = torch.rand(9, generator=gen, dtype=torch.float64)
    x = torch.randn(3, generator=gen, dtype=torch.float64)
    new = nlms_step(c, phi, x, lr=1.0)
    torch.testing.assert_close(phi @ new, x)
    half = nlms_step(c, phi, x, lr=0.5)
    torch.testing.assert_close(phi @ half - x, 0.5 * (phi @ c - x))


def test_sequence_equals_loop_of_steps(gen):
    c = torch.randn(9, 2, generator=gen, dtype=torch.float64)
    phis = torch.rand(20, 9, generator=gen, dtype=torch.float64)
    xs = torch.randn(20, 2, generator=gen, dtype=torch.float64)
    ref = c.clone()
    for p, x in zip(phis, xs):
        ref = nlms_step(ref, p, x, lr=0.7)
    out = nlms_sequence(c.clone(), phis, xs, lr=0.7)
    torch.testing.assert_close(out, ref)

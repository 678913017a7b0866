import math

import pytest
import torch

DTYPES = [torch.float32, torch.float64]
BATCH_SHAPES = [(), (10,), (4, 5)]


def tol(dtype, f64=1e-10, f32=1e-4):
    return f64 if dtype == torch.float64 else f32


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(1234)


def uniform(shape, low, high, gen, dtype=torch.float64):
    return low + (high - low) * torch.rand(shape, generator=gen, dtype=dtype)


def deg(x):
    return math.radians(x)

"""Tool use (thesis ch. 5.4.2, Fig. 6.15/6.17): a tool is a constant right factor, k T; refining n2
alone absorbs it, n1 alone cannot (eq. 5.21)."""

import copy
import math

import pytest
import torch

from kbm_torch.data import sample_intra
from kbm_torch.decomposition import ComposedKBM
from kbm_torch.robots import thesis_arm

F64 = torch.float64
DELTA = math.radians(45)
TOOL = 0.2  # thesis_arm(tool=0.2): last link 200 -> 400 mm (thesis ch. 6.3.2)


@pytest.fixture(scope="module")
def arms():
    return thesis_arm(8, dtype=F64), thesis_arm(8, tool=TOOL, dtype=F64)


@pytest.fixture(scope="module")
def learned(arms):
    model = ComposedKBM(8, (4, 4), dtype=F64)
    return model.fit_independent(arms[0], 90, delta=DELTA, generator=torch.Generator().manual_seed(0))


def stream(arm, n, seed):
    theta = sample_intra(n, 8, DELTA, generator=torch.Generator().manual_seed(seed), dtype=F64)
    return theta, arm.pose(theta)


def mean_error(model, arm):
    theta, poses = stream(arm, 500, 99)
    return float((model.position(theta) - poses[..., :3, 3]).norm(dim=-1).mean())


def test_the_tool_is_a_constant_right_factor(arms):
    theta, poses = stream(arms[0], 20, 1)
    tool = torch.eye(4, dtype=F64)
    tool[0, 3] = TOOL  # along x of the last DH frame
    assert (poses @ tool - arms[1].pose(theta)).abs().max() < 1e-14


def test_refining_n2_alone_absorbs_the_tool(arms, learned):
    plain, tooled = arms
    model = copy.deepcopy(learned)
    before = mean_error(model, tooled)
    assert before == pytest.approx(TOOL, rel=1e-6)  # the whole tool length is missing
    n1_state = {k: v.clone() for k, v in model.parts[0].state_dict().items() if isinstance(v, torch.Tensor)}
    model.partial_fit(*stream(tooled, 300, 2), parts=[-1])
    after_300 = mean_error(model, tooled)
    model.partial_fit(*stream(tooled, 300, 3), parts=[1])
    after_600 = mean_error(model, tooled)
    assert model.fit_info_.parts == (1,) and model.fit_info_.shares == (1.0,)
    assert after_300 < before / 10  # measured: 0.2 m -> 11 mm
    assert after_600 < after_300 < before  # and it keeps falling (measured 5.4 mm)
    for k, v in model.parts[0].state_dict().items():  # n1 is unchanged
        if isinstance(v, torch.Tensor):
            assert torch.equal(v, n1_state[k]), k
    both = copy.deepcopy(learned).partial_fit(*stream(tooled, 300, 2), ratio=0.5)
    assert mean_error(both, tooled) > after_300  # refining both is slower (thesis Fig. 6.15b)


def test_refining_n1_alone_cannot(arms, learned):
    model = copy.deepcopy(learned).partial_fit(*stream(arms[1], 300, 2), parts=[0])
    assert mean_error(model, arms[1]) > 0.5 * TOOL

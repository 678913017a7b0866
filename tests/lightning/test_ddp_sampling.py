import pytest
import torch
from torch.utils.data import TensorDataset

pytest.importorskip("lightning")

from kbm_torch.lightning._sampling import UnpaddedBatchSampler, training_loader  # noqa: E402


@pytest.mark.parametrize("n, batch, world", [(601, 50, 2), (601, 50, 3), (7, 3, 4), (10, 5, 2), (1, 4, 3)])
@pytest.mark.parametrize("shuffle", [False, True])
def test_unpadded_sampler_splits_without_repeats(n, batch, world, shuffle):
    parts = [
        list(UnpaddedBatchSampler(range(n), batch, rank=r, world=world, shuffle=shuffle, seed=5)) for r in range(world)
    ]
    assert len({len(p) for p in parts}) == 1  # DDP synchronises every step: equal batch counts
    flat = sorted(i for p in parts for b in p for i in b)
    assert flat == list(range(n))  # every sample once, none repeated
    assert all(len(b) <= batch for p in parts for b in p)
    one = [i for b in UnpaddedBatchSampler(range(n), batch, shuffle=shuffle, seed=5) for i in b]
    merged = [i for k in range(len(parts[0])) for p in parts for i in p[k]]
    assert merged == one  # batch k of the one-process order goes to rank k mod world


def test_unpadded_sampler_reshuffles_per_epoch_and_checks_batch_size():
    s = UnpaddedBatchSampler(range(50), 50, shuffle=True, seed=0)
    first = list(s)[0]
    s.set_epoch(1)
    assert list(s)[0] != first and sorted(list(s)[0]) == list(range(50))
    with pytest.raises(ValueError, match="batch_size"):
        UnpaddedBatchSampler(range(5), 0)


def test_training_loader_yields_batched_tensors_and_empty_padding():
    ds = TensorDataset(torch.arange(7.0)[:, None], torch.arange(7.0)[:, None] * 2)

    class _Trainer:
        global_rank, world_size = 1, 2

    batches = list(training_loader(ds, 4, _Trainer()))
    assert [b[0].shape for b in batches] == [torch.Size([3, 1])]
    batches = list(training_loader(ds, 3, _Trainer()))
    assert [b[0].shape[0] for b in batches] == [3, 0]  # batches 1 and 3 of 0..2; batch 3 is past the end


def test_residual_net_empty_batch_gives_zero_loss_reaching_every_parameter():
    """DDP padding hands some ranks an empty batch: its loss must be 0 (not NaN) and still backpropagate."""
    from kbm_torch.lightning import KBMResidualNet

    task = KBMResidualNet(3, hidden=4)
    empty = torch.zeros(0, 3, dtype=torch.float64)
    loss = task.training_step((empty, torch.zeros(0, 3, dtype=torch.float64)), 1)
    loss.backward()
    assert float(loss.detach()) == 0.0
    assert all(p.grad is not None and bool((p.grad == 0).all()) for p in task.parameters() if p.requires_grad)


def test_simulated_datamodule_refuses_a_chain_no_kbm_can_learn(tmp_path):
    """A mimic joint driven by a joint on the same path doubles its trigonometric order: the datamodule
    (whose tasks learn with order-1 KBMs) refuses it instead of producing a model that cannot be exact."""
    from kbm_torch.lightning import SimulatedRobotDataModule
    from tests.robots.test_mimic import ON_PATH

    path = tmp_path / "on_path.urdf"
    path.write_text(ON_PATH)
    with pytest.raises(ValueError, match="order 2"):
        SimulatedRobotDataModule(robot="urdf", urdf=str(path), end_link="l3", dof=2)

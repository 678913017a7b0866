"""The exploration of independent learning (thesis Alg. 14/15): vary one part's joints while the
others rest at a reference configuration.

For parts ``1..m`` with reference ``theta~`` the sub-kinematics are (Alg. 13 unrolled)
``k_1(theta_1) = k(theta_1, theta~_2, ..., theta~_m)`` and, for ``i >= 2``,
``k_i(theta_i) = k(theta~)^-1 k(theta~_1, .., theta_i, .., theta~_m)``; then
``k_1 k_2 ... k_m = k`` exactly. Each part's training set therefore needs end-effector poses only, at
configurations that differ from the reference in that part's joints, plus one pose at the
reference itself. :class:`ExplorationSets` lists the configurations in the order to visit them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .._validation import as_tensor, check_finite
from ..data import sample_uniform
from ..data._checks import check_count
from ..transforms import check_poses
from ._parts import part_slices, resolve_splits


@dataclass
class ExplorationSets:
    """Joint configurations for independent learning.

    Attributes:
        splits: joints per part, base first.
        reference: ``(dof,)`` the reference configuration ``theta~``.
        parts: per part an ``(n_i, dof)`` tensor of full configurations: part i's joints vary, the
            others equal ``reference``.
    """

    splits: tuple[int, ...]
    reference: torch.Tensor
    parts: tuple[torch.Tensor, ...]

    @property
    def dof(self) -> int:
        return sum(self.splits)

    @property
    def counts(self) -> tuple[int, ...]:
        """Samples per part (the reference pose comes on top)."""
        return tuple(int(p.shape[0]) for p in self.parts)

    @property
    def n_samples(self) -> int:
        """All poses to measure: ``1 + sum(counts)``."""
        return 1 + sum(self.counts)

    @property
    def theta(self) -> torch.Tensor:
        """``(n_samples, dof)``: the reference first, then part 1's configurations, part 2's, ..."""
        return torch.cat((self.reference[None], *self.parts))

    def split(self, poses: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Cut poses measured at :attr:`theta` (in that order) into the reference pose and per part.

        Args:
            poses: ``(n_samples, 4, 4)`` (or ``(n_samples, 3, 4)``) rigid transforms.

        Returns:
            ``(4, 4)`` reference pose and a list of ``(n_i, 4, 4)``.
        """
        if not isinstance(poses, torch.Tensor):
            raise TypeError(f"expected poses as a tensor of shape ({self.n_samples}, 4, 4), got {type(poses).__name__}")
        if poses.ndim != 3 or poses.shape[0] != self.n_samples:
            raise ValueError(
                f"expected one pose per configuration of ExplorationSets.theta, shape ({self.n_samples}, 4, 4), "
                f"got {tuple(poses.shape)}"
            )
        poses = check_poses(poses)
        chunks = list(torch.split(poses[1:], list(self.counts)))
        return poses[0], chunks

    def part_angles(self, i: int) -> torch.Tensor:
        """``(n_i, d_i)``: the joints of part i in its configurations."""
        return self.parts[i][:, part_slices(self.splits)[i]]


def exploration_sets(
    robot,
    splits,
    n_per_part=None,
    *,
    grid: int | None = None,
    reference=None,
    delta: float | None = None,
    low=None,
    high=None,
    generator: torch.Generator | None = None,
    dtype: torch.dtype | None = None,
    device=None,
) -> ExplorationSets:
    """Configurations to visit for independent learning: per part, its joints uniform in a box,
    the other joints at the reference.

    Args:
        robot: a :class:`~kbm_torch.robots.Robot` (its ``dof`` is checked against ``splits``; its
            joint limits are the default box, its dtype / device the defaults), or a callable fk,
            or None (then give ``delta`` or ``low``/``high``, and ``splits`` as a sequence).
        splits: joints per part (see :func:`~kbm_torch.decomposition.ComposedKBM`), or an int /
            None when ``robot`` gives the dof.
        n_per_part: samples per part, an int or one int per part (``3**d_i`` determine a KBM part),
            drawn uniformly in the box.
        grid: instead of ``n_per_part``: a regular lattice of ``grid`` nodes per joint spanning the
            box (``grid**d_i`` configurations per part; the PSOM's regular sampling, thesis ch. 6.3.1).
        reference: ``(dof,)`` reference configuration; default the centre of the box.
        delta: the box ``|theta_j| <= delta`` (thesis eq. 6.2, ``Theta_intra(delta)``), radians.
        low, high: ``(dof,)`` (or scalar) bounds of the box instead of ``delta``.
        generator: for reproducible draws.
        dtype, device: of the configurations.

    Returns:
        :class:`ExplorationSets`; measure the poses at ``sets.theta`` and call
        ``ComposedKBM.fit_independent(sets, poses)``.
    """
    dof = getattr(robot, "dof", None)
    if dof is None:
        if splits is None or isinstance(splits, int):
            raise ValueError("without a robot (an object with .dof) give splits as a sequence of joint counts")
        try:
            dof = sum(int(s) for s in splits)
        except (TypeError, ValueError):
            raise TypeError(f"expected splits as a sequence of ints (joints per part), got {splits!r}") from None
    splits = resolve_splits(dof, splits)
    dtype = dtype or getattr(robot, "dtype", None) or torch.get_default_dtype()
    device = device if device is not None else getattr(robot, "device", None)
    lo, hi = _box(robot, dof, delta, low, high, dtype, device)
    if (grid is None) == (n_per_part is None):
        raise ValueError(
            "give either n_per_part (random samples per part) or grid (nodes per joint), not both or neither"
        )
    if grid is not None:
        check_count(grid, "grid", 1)
    counts = _counts(n_per_part, len(splits)) if grid is None else tuple(grid**d for d in splits)
    if reference is None:
        ref = (lo + hi) / 2
    else:
        ref = as_tensor(reference, name="reference", dtype=dtype, device=device).to(dtype=dtype, device=device)
        if ref.shape != (dof,):
            raise ValueError(f"expected reference of shape ({dof},) (one angle per joint), got {tuple(ref.shape)}")
        check_finite(ref, "reference")
    parts = []
    for sl, n in zip(part_slices(splits), counts):
        theta = ref.expand(n, dof).clone()  # (n, dof)
        if grid is None:
            theta[:, sl] = sample_uniform(n, lo[sl], hi[sl], generator=generator, dtype=dtype, device=device)
        else:
            theta[:, sl] = _lattice(lo[sl], hi[sl], grid)
        parts.append(theta)
    return ExplorationSets(splits, ref, tuple(parts))


def _box(robot, dof, delta, low, high, dtype, device):
    kw = dict(dtype=dtype, device=device)
    if delta is not None:
        if low is not None or high is not None:
            raise ValueError("give either delta or low/high, not both")
        d = float(delta)
        if not d > 0 or d == float("inf"):
            raise ValueError(f"expected delta > 0 and finite (radians), got {delta!r}")
        return torch.full((dof,), -d, **kw), torch.full((dof,), d, **kw)
    if low is None and high is None:
        limits = getattr(robot, "joint_limits", None)
        if limits is None:
            raise ValueError("give delta or low/high (the box to explore); only a Robot supplies joint limits")
        return limits[:, 0].to(**kw), limits[:, 1].to(**kw)
    if low is None or high is None:
        raise ValueError("give both low and high")
    lo = as_tensor(low, name="low", **kw).to(**kw).expand(dof).clone()
    hi = as_tensor(high, name="high", **kw).to(**kw).expand(dof).clone()
    check_finite(lo, "low")
    check_finite(hi, "high")
    if bool((hi < lo).any()):
        raise ValueError(f"expected low <= high for every joint, got low={lo.tolist()}, high={hi.tolist()}")
    return lo, hi


def _lattice(lo: torch.Tensor, hi: torch.Tensor, k: int) -> torch.Tensor:
    """``(k**d, d)`` nodes ``lo + (hi - lo) * {0, 1/(k-1), .., 1}`` per joint (the centre for k = 1),
    the first joint varying fastest."""
    u = torch.linspace(0, 1, k, dtype=lo.dtype, device=lo.device) if k > 1 else lo.new_full((1,), 0.5)
    axes = [lo[j] + (hi[j] - lo[j]) * u for j in range(lo.shape[0])]
    mesh = torch.meshgrid(*reversed(axes), indexing="ij")  # last joint slowest
    return torch.stack([g.reshape(-1) for g in reversed(mesh)], dim=1)


def _counts(n_per_part, m: int) -> tuple[int, ...]:
    if isinstance(n_per_part, int) and not isinstance(n_per_part, bool):
        counts = (n_per_part,) * m
    else:
        try:
            counts = tuple(n_per_part)
        except TypeError:
            raise TypeError(f"expected n_per_part as an int or {m} ints, got {type(n_per_part).__name__}") from None
        if len(counts) != m:
            raise ValueError(f"expected n_per_part as an int or one int per part ({m}), got {counts!r}")
    for n in counts:
        check_count(n, "n_per_part", 1)
    return counts

"""Hypothesis strategies and settings shared by the property-based suite (issue 13).

Not a test module (no ``test_`` prefix); the test files import it as ``prop_strategies`` (pytest's
default import mode puts this folder on ``sys.path``, as for ``tests/conftest.py``).

Every test uses :data:`PROP` (or :func:`prop`): ``derandomize=True`` so a CI run draws the same
examples every time, no example database, no deadline (the machines are shared and slow).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

DTYPES = (torch.float32, torch.float64)


def prop(max_examples: int):
    """Reproducible settings with ``max_examples`` examples."""
    return settings(
        max_examples=max_examples,
        deadline=None,
        derandomize=True,
        database=None,
        print_blob=True,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


def tol(dtype: torch.dtype, f64: float = 1e-10, f32: float = 1e-4) -> float:
    return f64 if dtype == torch.float64 else f32


# ------------------------------------------------------------------ scalars and tensors
def floats(lo: float, hi: float):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


dtypes = st.sampled_from(DTYPES)
# batch shapes (), (n,), (n, m)
batch_shapes = st.one_of(
    st.just(()),
    st.tuples(st.integers(1, 5)),
    st.tuples(st.integers(1, 4), st.integers(1, 3)),
)
seeds = st.integers(0, 2**31 - 1)


def generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def uniform(shape, low, high, seed: int, dtype=torch.float64) -> torch.Tensor:
    """Uniform samples in ``[low, high)``, drawn in float64 (so both dtypes see the same numbers)."""
    g = generator(seed)
    return (low + (high - low) * torch.rand(tuple(shape), generator=g, dtype=torch.float64)).to(dtype)


# Opening angles: (0, pi) away from pi/2 (check_alpha refuses |cos alpha| < 1e-3) and away from the
# ends (the basis matrix has tan(alpha/2) and 1/(1 - cos alpha) in it).
alphas = st.one_of(floats(0.15, math.pi / 2 - 0.15), floats(math.pi / 2 + 0.15, math.pi - 0.15))


# ------------------------------------------------------------------ random DH arms
@dataclass(frozen=True)
class DHArm:
    a: tuple
    alpha: tuple
    d: tuple
    offset: tuple

    @property
    def dof(self) -> int:
        return len(self.a)

    def robot(self, dtype=torch.float64):
        from kbm_torch.robots import from_dh

        return from_dh(list(self.a), list(self.alpha), list(self.d), list(self.offset), dtype=dtype)


@st.composite
def dh_arms(draw, min_dof: int = 1, max_dof: int = 4) -> DHArm:
    """Random revolute DH arm: a in [0.05, 0.5], alpha/offset in [-pi, pi], d in [-0.3, 0.3]."""
    dof = draw(st.integers(min_dof, max_dof))
    col = lambda lo, hi: tuple(draw(st.lists(floats(lo, hi), min_size=dof, max_size=dof)))
    return DHArm(col(0.05, 0.5), col(-math.pi, math.pi), col(-0.3, 0.3), col(-math.pi, math.pi))


# ------------------------------------------------------------------ random URDF trees
JOINT_KINDS = ("revolute", "continuous", "prismatic", "fixed")


@dataclass
class UJoint:
    name: str
    kind: str
    parent: str
    child: str
    xyz: list | None  # None: no xyz attribute (default 0); no <origin> when xyz and rpy are None
    rpy: list | None
    axis: list | None  # None: no <axis> element (URDF default (1, 0, 0))
    limit: list | None  # [lower, upper] or None: no <limit> element


@dataclass
class UTree:
    """A well-formed URDF tree; ``links[0]`` is the root. :meth:`xml` writes it (floats by ``repr``)."""

    name: str
    links: list
    joints: list
    order: list = field(default_factory=list)  # file order of the elements: ("link", i) / ("joint", i)
    sep: str = " "  # separator of the numbers in an attribute
    declaration: bool = False  # start with an <?xml ...?> declaration

    def parent_joint(self, link: str):
        return next((j for j in self.joints if j.child == link), None)

    def path(self, link: str) -> list:
        """Joints root -> ``link``."""
        out = []
        j = self.parent_joint(link)
        while j is not None:
            out.append(j)
            j = self.parent_joint(j.parent)
        return out[::-1]

    def movable_ends(self) -> list:
        return [link for link in self.links if any(j.kind != "fixed" for j in self.path(link))]

    def xml(self, overrides: dict | None = None) -> str:
        """The document; ``overrides`` maps ``(joint index, attribute)`` to raw text (for malformed ones)."""
        o = overrides or {}
        num = lambda v: self.sep.join(repr(float(x) + 0.0) if isinstance(x, float) else str(x) for x in v)
        parts = ['<?xml version="1.0" encoding="utf-8"?>'] if self.declaration else []
        parts.append(f'<robot name="{self.name}">')
        order = self.order or [("link", i) for i in range(len(self.links))] + [
            ("joint", i) for i in range(len(self.joints))
        ]
        for kind, i in order:
            if kind == "link":
                parts.append(f'  <link name="{self.links[i]}"/>')
                continue
            j = self.joints[i]
            g = lambda attr, default, i=i: o.get((i, attr), default)
            lines = [f'  <joint name="{g("name", j.name)}" type="{g("type", j.kind)}">']
            if (i, "no_parent") not in o:
                lines.append(f'    <parent link="{g("parent", j.parent)}"/>')
            if (i, "no_child") not in o:
                lines.append(f'    <child link="{g("child", j.child)}"/>')
            attrs = [
                f'{a}="{g(a, num(v) if v is not None else None)}"'
                for a, v in (("xyz", j.xyz), ("rpy", j.rpy))
                if v is not None or (i, a) in o
            ]
            if attrs:
                lines.append(f"    <origin {' '.join(attrs)}/>")
            if j.axis is not None or (i, "axis") in o:
                lines.append(f'    <axis xyz="{g("axis", num(j.axis or [1.0, 0.0, 0.0]))}"/>')
            if j.limit is not None or (i, "lower") in o or (i, "upper") in o:
                lim = j.limit or [-1.0, 1.0]
                lines.append(
                    f'    <limit lower="{g("lower", num(lim[:1]))}" upper="{g("upper", num(lim[1:]))}" '
                    'effort="10" velocity="1"/>'
                )
            lines.append("  </joint>")
            parts += lines
        parts.append("</robot>")
        return "\n".join(parts) + "\n"


def _vector(draw, lo, hi, n=3):
    return draw(st.lists(floats(lo, hi), min_size=n, max_size=n))


@st.composite
def unit_axes(draw):
    """A random axis: a coordinate axis (sign +-) or a random direction, normalised (URDF says unit),
    sometimes scaled (both readers normalise), or None (no <axis>: the default (1, 0, 0))."""
    kind = draw(st.sampled_from(("coordinate", "direction", "scaled", "default")))
    if kind == "default":
        return None
    if kind == "coordinate":
        k, s = draw(st.integers(0, 2)), draw(st.sampled_from((-1.0, 1.0)))
        v = [0.0, 0.0, 0.0]
        v[k] = s
        return v
    v = _vector(draw, -1.0, 1.0)
    n = math.sqrt(sum(x * x for x in v))
    if n < 0.2:
        v, n = [0.0, 0.0, 1.0], 1.0
    scale = draw(floats(0.5, 3.0)) if kind == "scaled" else 1.0
    return [scale * x / n for x in v]


@st.composite
def origins(draw):
    """``(xyz, rpy)``; either may be None (attribute left out); rpy sometimes at gimbal lock (pitch
    +-pi/2) or beyond +-pi."""
    xyz = None if draw(st.integers(0, 5)) == 0 else _vector(draw, -1.0, 1.0)
    style = draw(st.sampled_from(("plain", "plain", "missing", "gimbal", "wide")))
    if style == "missing":
        return xyz, None
    rpy = _vector(draw, -2 * math.pi, 2 * math.pi) if style == "wide" else _vector(draw, -math.pi, math.pi)
    if style == "gimbal":
        rpy[1] = draw(st.sampled_from((math.pi / 2, -math.pi / 2)))
    return xyz, rpy


@st.composite
def urdf_trees(draw, min_joints: int = 1, max_joints: int = 6, chain: bool | None = None) -> UTree:
    """Random well-formed URDF tree: 1-6 joints of random type, random origins/axes/limits, a chain
    (every joint hangs from the previous child) or a tree with branches, elements in random file order."""
    n = draw(st.integers(min_joints, max_joints))
    is_chain = draw(st.booleans()) if chain is None else chain
    links = [f"link_{i}" for i in range(n + 1)]
    joints = []
    for i in range(n):
        parent = links[i] if is_chain else links[draw(st.integers(0, i))]
        kind = draw(st.sampled_from(JOINT_KINDS))
        xyz, rpy = draw(origins())
        axis = draw(unit_axes()) if kind != "fixed" else None
        if kind == "revolute" or kind == "prismatic":
            lower = draw(floats(-3.0, 3.0))
            limit = [lower, lower + draw(floats(0.0, 3.0))]
        elif kind == "continuous" and draw(st.booleans()):
            limit = [-1.0, 1.0]  # ignored by URDF consumers for continuous joints
        else:
            limit = None
        joints.append(UJoint(f"joint_{i}", kind, parent, links[i + 1], xyz, rpy, axis, limit))
    if not any(j.kind != "fixed" for j in joints):  # at least one movable joint
        joints[-1].kind = "revolute"
        joints[-1].axis = draw(unit_axes())
        joints[-1].limit = [-1.0, 1.0]
    order = [("link", i) for i in range(n + 1)] + [("joint", i) for i in range(n)]
    order = draw(st.permutations(order))
    sep = draw(st.sampled_from((" ", "  ")))  # urdfdom (Pinocchio) splits numbers on spaces only
    return UTree("fuzz", links, joints, list(order), sep=sep, declaration=draw(st.booleans()))

"""nn.Modules holding control points as buffers; they call the solvers."""
from .dbm import DBM
from .dbm_lagrangian import LagrangianDBM
from .kbm import KBM, NotFittedError

__all__ = ["DBM", "LagrangianDBM", "KBM", "NotFittedError"]

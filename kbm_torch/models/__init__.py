"""nn.Modules holding control points as buffers; they call the solvers."""
from .dbm import DBM
from .kbm import KBM, NotFittedError

__all__ = ["DBM", "KBM", "NotFittedError"]

"""nn.Modules holding control points as buffers; they call the solvers."""
from .kbm import KBM, NotFittedError

__all__ = ["KBM", "NotFittedError"]

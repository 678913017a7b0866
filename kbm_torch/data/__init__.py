"""Joint-space samplers and encoder noise for the thesis experiments (ch. 6.1)."""

from .noise import joint_noise
from .sampling import sample_extra, sample_intra, sample_uniform

__all__ = ["sample_intra", "sample_extra", "sample_uniform", "joint_noise"]

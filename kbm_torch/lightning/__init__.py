"""Lightning orchestration for kbm_torch (optional extra: ``pip install 'kbm_torch[lightning]'``).

The core package never imports this subpackage.
"""

try:
    import lightning  # noqa: F401
except ImportError as err:  # pragma: no cover - exercised only without the extra
    raise ImportError("kbm_torch.lightning needs Lightning: pip install 'kbm_torch[lightning]'") from err

from ._dist import close_process_group
from .data import FileDataModule, SimulatedRobotDataModule, StreamingRobotDataset, load_table, make_robot
from .tasks import KBMBatchFit, KBMIncremental, KBMResidualNet

__all__ = [
    "close_process_group",
    "KBMBatchFit",
    "KBMIncremental",
    "KBMResidualNet",
    "SimulatedRobotDataModule",
    "FileDataModule",
    "StreamingRobotDataset",
    "load_table",
    "make_robot",
]

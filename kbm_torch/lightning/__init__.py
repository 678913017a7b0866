"""Lightning orchestration for kbm_torch (optional extra: ``pip install 'kbm_torch[lightning]'``).

The core package never imports this subpackage.
"""

try:
    import lightning  # noqa: F401
except ImportError as err:  # pragma: no cover - exercised only without the extra
    raise ImportError("kbm_torch.lightning needs Lightning: pip install 'kbm_torch[lightning]'") from err

from ._dist import close_process_group
from .callbacks import CoefficientSummary, FinalErrors
from .data import FileDataModule, SimulatedRobotDataModule, StreamingRobotDataset, load_table, make_robot
from .data_composed import ComposedRobotDataModule
from .data_dynamics import SimulatedDynamicsDataModule, make_dynamics_robot
from .tasks import KBMBatchFit, KBMIncremental, KBMResidualNet
from .tasks_composed import ComposedKBMFit
from .tasks_dbm import DBMBatchFit

__all__ = [
    "close_process_group",
    "CoefficientSummary",
    "FinalErrors",
    "KBMBatchFit",
    "KBMIncremental",
    "KBMResidualNet",
    "ComposedKBMFit",
    "DBMBatchFit",
    "SimulatedRobotDataModule",
    "ComposedRobotDataModule",
    "SimulatedDynamicsDataModule",
    "FileDataModule",
    "StreamingRobotDataset",
    "load_table",
    "make_robot",
    "make_dynamics_robot",
]

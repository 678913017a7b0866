"""Learning on a stream at control-loop rates: lean per-sample learners and a time-budgeted runner.

- :class:`OnlineNLMS`: NLMS on a KBM, one sample per call, in place (equal to ``KBM.partial_fit``).
- :class:`OnlineRLS`: the Kalman / RLS update of a KBM's posterior in one pass over its covariance.
- :class:`OnlineComposed`: concurrent learning of a ComposedKBM (equal to ``partial_fit(chunk=1)``).
- :func:`run_stream`: a learner on a fixed-rate stream with a time budget per sample; reports
  latencies and missed deadlines (:class:`StreamReport`).

Example:
    >>> import torch
    >>> from kbm_torch import KBM
    >>> from kbm_torch.online import OnlineNLMS, run_stream
    >>> from kbm_torch.robots import thesis_arm
    >>> arm = thesis_arm(3, dtype=torch.float64)
    >>> theta = torch.rand(200, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) - 0.5
    >>> report = run_stream(OnlineNLMS(KBM(3, 3, dtype=torch.float64)), theta, arm.position(theta), budget_s=1e-3)
    >>> report.n_samples, report.updated
    (200, 200)
"""

from .composed import OnlineComposed
from .nlms import OnlineNLMS
from .rls import OnlineRLS
from .stream import StreamReport, run_stream

__all__ = ["OnlineComposed", "OnlineNLMS", "OnlineRLS", "StreamReport", "run_stream"]

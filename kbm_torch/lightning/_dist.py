"""Process-group teardown for DDP runs on the CPU."""

from __future__ import annotations

import torch.distributed as dist


def close_process_group() -> None:
    """Destroy the default process group, if any, after a barrier.

    Lightning leaves the gloo process group alive at exit; its background threads then sometimes
    make the interpreter abort while shutting down ("terminate called without an active exception",
    SIGABRT) after all the work is done. Call this at the end of a DDP script.
    """
    if dist.is_available() and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()

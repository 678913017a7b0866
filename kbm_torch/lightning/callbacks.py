"""What a run reports: a model summary that counts the learned coefficients, and the final errors.

Lightning's model summary counts ``nn.Parameter`` s. A closed-form or NLMS KBM holds its control
points as *buffers* (they are never trained by an optimizer; gradient mode, ``KBM.trainable()``,
makes them parameters), so the default summary says "0 params" for a model with thousands of
learned coefficients. :class:`CoefficientSummary` counts those buffers as non-trainable parameters;
the tasks put it in place of the trainer's default summary (``configure_callbacks``), so checkpoints
(whose ``state_dict`` does not tell buffers from parameters) and DDP are unchanged.
"""

from __future__ import annotations

import lightning as L
from lightning.pytorch.callbacks import ModelSummary
from lightning.pytorch.utilities.model_summary import ModelSummary as Summary
from torch import nn

# buffers that hold learned coefficients (KBM and its decomposition parts)
COEFFICIENT_BUFFERS = ("control_points",)


def coefficient_count(module: nn.Module) -> int:
    """Elements of the learned-coefficient buffers (:data:`COEFFICIENT_BUFFERS`) in ``module``."""
    return sum(b.numel() for name, b in module.named_buffers() if name.rsplit(".", 1)[-1] in COEFFICIENT_BUFFERS)


class _CoefficientModelSummary(Summary):
    """Lightning's summary table, with the coefficient buffers counted as (non-trainable) parameters."""

    @property
    def param_nums(self) -> list[int]:
        return [layer.num_parameters + coefficient_count(layer._module) for layer in self._layer_summary.values()]

    @property
    def total_parameters(self) -> int:
        return super().total_parameters + coefficient_count(self._model)

    @property
    def total_layer_params(self) -> int:
        return sum(self.param_nums)


class CoefficientSummary(ModelSummary):
    """:class:`~lightning.pytorch.callbacks.ModelSummary` that also counts learned control points held as
    buffers (closed-form and incremental KBMs): "Non-trainable params" is then the number of learned
    coefficients. The tasks substitute it for the trainer's default summary; pass it yourself as a
    callback for other modules.

    Args:
        max_depth: as for ``ModelSummary`` (0: no summary).
    """

    def _summary(self, trainer, pl_module):
        return _CoefficientModelSummary(pl_module, max_depth=self._max_depth)


def summary_callbacks(module: L.LightningModule) -> list[L.Callback]:
    """For ``configure_callbacks``: a :class:`CoefficientSummary` in place of the trainer's plain
    ``ModelSummary`` (same depth), or nothing when the summary is off (``enable_model_summary=False``)
    or another summary (e.g. ``RichModelSummary``) was chosen."""
    trainer = module._trainer
    plain = [cb for cb in (trainer.callbacks if trainer is not None else []) if type(cb) is ModelSummary]
    return [CoefficientSummary(max_depth=plain[0]._max_depth)] if plain else []


class FinalErrors(L.Callback):
    """Print the last logged validation errors at the end of ``fit`` (``kbm fit`` adds it).

    The task's ``error_unit`` (``(name, factor)``; positions: ``("mm", 1000)``) converts the logged
    values (metres, N m, ...) for printing; the logged metrics themselves are unchanged.
    """

    def on_fit_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.is_global_zero:
            print(final_errors_table(trainer.callback_metrics, getattr(pl_module, "error_unit", ("", 1.0))))


def final_errors_table(metrics, unit: tuple[str, float]) -> str:
    """The ``val/*_error`` entries of ``metrics`` as a small table in ``unit = (name, factor)``."""
    name, factor = unit
    rows = [(k, float(v) * factor) for k, v in metrics.items() if k.startswith("val/") and k.endswith("_error")]
    if not rows:
        return "final validation errors: none logged (no validation set, or the model was never fitted)"
    width = max(len(k) for k, _ in rows)
    lines = [f"final validation errors ({name}):" if name else "final validation errors:"]
    lines += [f"  {k:<{width}}  {v:12.4f} {name}".rstrip() for k, v in rows]
    return "\n".join(lines)

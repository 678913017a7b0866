"""Input checks for the public boundary: clear messages, no silent garbage.

Validate once where the user hands data in, never in inner loops.
"""

from __future__ import annotations

import numpy as np
import torch

#: the model dtypes by the names configs and estimators use
DTYPE_NAMES = {"float32": torch.float32, "float64": torch.float64}


def dtype_from_name(name, *, note: str = "") -> torch.dtype:
    """The torch dtype named ``"float32"`` or ``"float64"`` (a ``ValueError`` naming the choices otherwise;
    ``note`` is appended to the choices in the message)."""
    if isinstance(name, str) and name in DTYPE_NAMES:
        return DTYPE_NAMES[name]
    raise ValueError(f"dtype must be one of {list(DTYPE_NAMES)}{note}, got {name!r}")


def _complex_error(name: str, dtype) -> TypeError:
    return TypeError(
        f"expected real joint angles / values for {name}, got {dtype}; "
        f"pass the real part explicitly ({name}.real) if that is intended"
    )


def check_real(x, name: str) -> None:
    """Refuse complex input: casting it to a floating dtype would silently drop the imaginary part.

    Covers tensors, NumPy arrays and scalars, and Python ``complex``; other sequences are left to
    :func:`as_tensor` (torch refuses complex entries of lists).
    """
    if isinstance(x, torch.Tensor):
        if x.is_complex():
            raise _complex_error(name, x.dtype)
    elif isinstance(x, complex) or (isinstance(x, (np.ndarray, np.generic)) and np.iscomplexobj(x)):
        raise _complex_error(name, getattr(x, "dtype", "complex"))


def check_model_dtype(dtype) -> torch.dtype:
    """A model's parameter dtype: ``None`` (``torch.get_default_dtype()``) or a real floating dtype.

    Raises:
        TypeError: for integer, bool or complex dtypes (and non-dtypes), which would truncate the
            weights or drop imaginary parts of the inputs.
    """
    dtype = torch.get_default_dtype() if dtype is None else dtype
    if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point and not dtype.is_complex):
        raise TypeError(f"expected a real floating model dtype such as torch.float32 or torch.float64, got {dtype!r}")
    return dtype


def as_tensor(
    x, *, name: str, like: torch.Tensor | None = None, dtype=None, device=None, owner: str = "the model"
) -> torch.Tensor:
    """Turn ``x`` into a floating tensor; refuse complex input and a dtype/device that differs from ``like``.

    Args:
        x: array-like or tensor.
        name: argument name used in error messages.
        like: a reference tensor (e.g. the model's control points). A tensor ``x`` on another
            device or of another floating dtype is an error, not a silent cast.
        dtype, device: used to build a tensor from non-tensor input when ``like`` is None.
        owner: what ``like`` belongs to, for messages ("the model", "the robot").
    """
    check_real(x, name)
    if like is not None:
        dtype, device = like.dtype, like.device
    if isinstance(x, torch.Tensor):
        if not (x.is_floating_point()):
            x = x.to(dtype or torch.get_default_dtype())
        if like is not None:
            if x.device != like.device:
                raise ValueError(
                    f"{name} is on device {x.device} but {owner} is on {like.device}; "
                    f"move it with {name}.to({str(like.device)!r}) or {owner} with .to()"
                )
            if x.dtype != like.dtype:
                raise TypeError(
                    f"{name} has dtype {x.dtype} but {owner} has dtype {like.dtype}; "
                    f"cast with {name}.to({like.dtype}) or {owner} with .to({x.dtype})"
                )
        return x
    try:
        return torch.as_tensor(x, dtype=dtype or torch.get_default_dtype(), device=device)
    except TypeError as err:
        if "complex" in str(err):  # e.g. a list holding Python complex numbers
            raise _complex_error(name, "complex") from None
        raise


def _vmapped(x: torch.Tensor) -> bool:
    """Whether ``x`` is batched by ``torch.func.vmap`` at some functorch level (then its values cannot be
    read); the gradient transforms (``grad``, ``jacrev``, ``jacfwd``) alone leave them readable."""
    functorch = torch._C._functorch
    while functorch.is_functorch_wrapped_tensor(x):
        if functorch.is_batchedtensor(x):
            return True
        x = functorch.get_unwrapped(x)
    return False


def host_readable(x: torch.Tensor) -> bool:
    """Whether the values of ``x`` can be read on the host now, so that a check may branch on them.

    False while a graph is traced or values are batched: ``torch.compile`` and ``torch.export``
    (``torch.compiler.is_compiling()``), ``torch.jit.trace``, ``torch.func.vmap`` (``x`` batched at
    some functorch level), and fake or meta tensors. There a ``bool(...)`` of data would break the
    graph, fail (vmap) or bake one trace's answer into the program, so the value checks of the public
    boundary (:func:`check_finite`, the models' fitted flags) skip themselves. Under ``torch.func.grad``,
    ``jacrev`` and ``jacfwd`` without ``vmap`` the values are readable and the checks run.
    """
    return not (
        torch.compiler.is_compiling()  # first: under dynamo the calls below would break the graph
        or torch.jit.is_tracing()
        or _vmapped(x)
        or isinstance(x, torch._subclasses.FakeTensor)
        or x.is_meta
    )


def check_finite(x: torch.Tensor, name: str) -> None:
    """Refuse NaN / inf in ``x`` (a ``ValueError`` with the count); skipped where the values cannot be
    read (:func:`host_readable`: compile, export, vmap)."""
    if not host_readable(x):
        return
    if not bool(torch.isfinite(x).all()):
        n_bad = int((~torch.isfinite(x)).sum())
        raise ValueError(
            f"{name} contains {n_bad} non-finite value(s) (NaN or inf); drop or repair those samples before calling"
        )


def check_last_dim(x: torch.Tensor, size: int, name: str, what: str) -> None:
    if x.ndim == 0 or x.shape[-1] != size:
        raise ValueError(f"expected {name} of shape (..., {size}) ({what}), got {tuple(x.shape)}")


def check_same_batch(a: torch.Tensor, b: torch.Tensor, name_a: str, name_b: str) -> None:
    if a.shape[:-1] != b.shape[:-1]:
        raise ValueError(
            f"{name_a} and {name_b} must have the same leading (sample) dimensions, "
            f"got {tuple(a.shape[:-1])} and {tuple(b.shape[:-1])}"
        )


def check_option(
    value,
    name: str,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    integer: bool = False,
    what: str = "",
):
    """A numeric option (``ridge``, ``e_max``, ``lr``, ``forgetting``, a tolerance, ...): a real number
    (not bool, not str), finite, within ``[low, high]`` (``low_open`` / ``high_open`` make the ends
    strict), an int when ``integer``. Returns it as ``float`` (``int`` when ``integer``).

    Raises:
        TypeError: not a real number (e.g. ``"0.1"`` or ``True``).
        ValueError: NaN, inf, or out of range; the message gives the range.
    """
    kinds = (int, np.integer) if integer else (int, float, np.integer, np.floating)
    if isinstance(value, torch.Tensor) and value.numel() == 1 and not value.is_complex():
        value = value.item()
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, kinds):
        kind = "an int" if integer else "a real number"
        raise TypeError(
            f"{name} must be {kind}{' (' + what + ')' if what else ''}, got {value!r} ({type(value).__name__})"
        )
    v = int(value) if integer else float(value)
    lo = "" if low is None else ("> " if low_open else ">= ") + f"{low:g}"
    hi = "" if high is None else ("< " if high_open else "<= ") + f"{high:g}"
    bounds = " and ".join(b for b in (lo, hi) if b)
    ok = np.isfinite(v)
    if ok and low is not None:
        ok = v > low if low_open else v >= low
    if ok and high is not None:
        ok = v < high if high_open else v <= high
    if not ok:
        raise ValueError(
            f"{name} must be a finite number{' ' + bounds if bounds else ''}"
            f"{' (' + what + ')' if what else ''}, got {value!r}"
        )
    return v


def check_target_scale(x: torch.Tensor, name: str = "x", *, limit: float = 1e100) -> None:
    """Refuse non-finite targets (as :func:`check_finite`) and targets whose squares overflow the float64
    fit statistics (|x| > ``limit``), from one reduction.

    The statistics hold sums of squared targets; past ~1e150 they overflow to inf and every fit
    (least squares residuals, the Bayesian evidence, PLS-1) turns to garbage. Rescaling is the user's
    choice of unit, so it is asked for, not done silently.
    """
    if x.numel() == 0:
        return
    big = float(x.detach().abs().amax())  # NaN if x has a NaN
    if big != big or big == float("inf"):
        check_finite(x, name)
    if big > limit:
        raise ValueError(
            f"{name} has entries of magnitude {big:.3g}, beyond {limit:g}: the squared-error statistics of a "
            f"fit would overflow float64; rescale the targets (e.g. x / {big:.0e}) and scale the predictions back"
        )


def device_memory_bytes(device: torch.device | str | None) -> int | None:
    """Total memory of a device: the GPU's for CUDA, the machine's physical memory for the CPU (None if unknown)."""
    dev = torch.device("cpu" if device is None else device)
    try:
        if dev.type == "cuda":
            return int(torch.cuda.get_device_properties(dev).total_memory)
        if dev.type == "cpu":
            import os

            return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError, RuntimeError):
        return None
    return None


def check_allocation(nbytes: int, *, what: str, device: torch.device | str | None, advice: str) -> None:
    """Refuse, before allocating, an array larger than the device's whole memory (a clear
    :class:`MemoryError` instead of an allocator failure or a machine that swaps)."""
    total = device_memory_bytes(device)
    if total is not None and nbytes > total:
        raise MemoryError(
            f"{what} needs {nbytes / 2**30:.1f} GiB, more than the {total / 2**30:.1f} GiB of {torch.device(device or 'cpu')}: "
            f"{advice}"
        )

"""Finding a data file under a root directory, checking it against its PROVENANCE, reading .mat files."""

from __future__ import annotations

import hashlib
import pathlib
import warnings

import torch

from ..exceptions import DataIntegrityWarning


def locate(root, folder: str, filename: str, where: str) -> pathlib.Path:
    """Path of ``root/folder/filename``, or a FileNotFoundError that says what to put where.

    Args:
        root: the directory holding the set's folder (e.g. ``../shared/data/external``).
        folder: the set's folder name.
        filename: the file inside it.
        where: where to get the file (for the message).
    """
    root = pathlib.Path(root).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(
            f"data root {str(root)!r} is not a directory; pass the directory that holds {folder!r}/ "
            f"(in this repository's CI: '../shared/data/external')"
        )
    path = root / folder / filename
    if not path.is_file():
        raise FileNotFoundError(
            f"expected the file {str(path)!r} ({filename} inside {folder}/ under the root you gave); "
            f"it is missing. Get it from {where} and put it there (see datasets/README.md)"
        )
    return path


def verify(path: pathlib.Path, size: int, sha256: str) -> bool:
    """Compare a file's size and sha256 with the recorded ones; warn on a mismatch.

    Returns:
        True when both match, False (after a :class:`DataIntegrityWarning`) otherwise.
    """
    actual_size = path.stat().st_size
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    if actual_size != size or digest != sha256:
        warnings.warn(
            f"{str(path)!r} is not the file recorded in its PROVENANCE.txt: expected {size} bytes with sha256 "
            f"{sha256}, got {actual_size} bytes with sha256 {digest}; results may not match the documented ones",
            DataIntegrityWarning,
            stacklevel=3,
        )
        return False
    return True


def load_mat(path: pathlib.Path) -> dict:
    """The variables of a MATLAB .mat file (scipy is imported here, not with the package)."""
    try:
        import scipy.io
    except ImportError as err:  # pragma: no cover - scipy is a dependency of pytorch-kinematics
        raise ImportError("reading .mat data files needs scipy: pip install scipy") from err
    try:
        raw = scipy.io.loadmat(str(path))
    except Exception as err:  # scipy's messages ("could not read bytes", ...) do not name the file
        raise ValueError(
            f"could not read the data file {str(path)!r} as .mat ({type(err).__name__}: {err}); it may be truncated, "
            "corrupt or of another format: re-download it (see the loader's docstring for the source)"
        ) from err
    return {k: v for k, v in raw.items() if not k.startswith("__")}


def mat_table(path: pathlib.Path, mats: dict, name: str, columns: int, layout: str = "") -> torch.Tensor:
    """Variable ``name`` of a loaded .mat file as a float64 ``(rows, columns)`` tensor, or a clear error."""
    if name not in mats:
        raise ValueError(f"{str(path)!r} has no variable {name!r}; found {sorted(mats)}")
    a = torch.as_tensor(mats[name], dtype=torch.float64)
    if a.ndim != 2 or a.shape[1] != columns:
        what = f" ({layout})" if layout else ""
        raise ValueError(f"expected {name} of shape (rows, {columns}){what}, got {tuple(a.shape)}")
    return a

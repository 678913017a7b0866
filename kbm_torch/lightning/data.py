"""LightningDataModules: simulated robots (generated in ``setup``) and data sets on disk."""

from __future__ import annotations

import hashlib
import json
import math
import os
import warnings

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, TensorDataset

from .._validation import dtype_from_name
from ..data import joint_noise, sample_extra, sample_intra
from ..robots import Robot, check_kbm_representable, from_urdf, thesis_arm
from ._sampling import training_loader

# Bump when the generated data change for the same options (sampling, noise model, file layout).
CACHE_VERSION = 2
# Options that do not change the generated sets (the URDF path is replaced by the URDF's content).
_NOT_IN_CACHE_KEY = ("cache_dir", "batch_size", "shuffle", "urdf")


def make_robot(
    robot: str = "thesis_arm",
    dof: int = 6,
    urdf: str | None = None,
    end_link: str | None = None,
    root_link: str | None = None,
    dtype=torch.float64,
    tool: float = 0.0,
) -> Robot:
    """``"thesis_arm"`` (the thesis's DH arm with ``dof`` joints, last link lengthened by ``tool``
    metres), ``"panda"`` or ``"urdf"`` (a file)."""
    if robot == "thesis_arm":
        return thesis_arm(dof, tool=tool, dtype=dtype)
    if robot == "panda":
        from ..robots import panda

        return panda(dtype=dtype)
    if robot == "urdf":
        if not urdf or not end_link:
            raise ValueError("robot='urdf' needs urdf=<path> and end_link=<link name>")
        return from_urdf(urdf, end_link, root_link, dtype=dtype)
    raise ValueError(f"robot must be 'thesis_arm', 'panda' or 'urdf', got {robot!r}")


class StreamingRobotDataset(IterableDataset):
    """Samples generated on the fly in batches: bounded memory for any number of samples.

    Batch ``k`` is generated from seed ``seed + k``; with several processes, rank ``r`` of ``W``
    takes the batches ``r, r + W, ...``, so the union over processes equals a one-process run
    (and summed normal equations are identical). Every rank yields the same number of batches, empty
    ones where the batches do not divide evenly: Lightning synchronises the ranks at every training
    step, so unequal counts would hang. Yields whole batches ``(theta, x)``.
    """

    def __init__(
        self,
        robot: Robot,
        n: int,
        batch_size: int,
        delta: float,
        noise: float,
        seed: int,
        rank: int = 0,
        world: int = 1,
    ):
        self.robot, self.n, self.batch_size = robot, n, batch_size
        self.delta, self.noise, self.seed, self.rank, self.world = delta, noise, seed, rank, world

    def __len__(self):
        return math.ceil(math.ceil(self.n / self.batch_size) / self.world)

    def __iter__(self):
        for k in range(self.rank, len(self) * self.world, self.world):
            size = max(0, min(self.batch_size, self.n - k * self.batch_size))  # 0: padding past the last batch
            g = torch.Generator().manual_seed(self.seed + k)
            theta = sample_intra(size, self.robot.dof, self.delta, generator=g, dtype=self.robot.dtype)
            x = self.robot.position(joint_noise(theta, self.noise, generator=g) if self.noise > 0 else theta)
            yield theta, x


class SimulatedRobotDataModule(L.LightningDataModule):
    """Thesis-style data for a simulated robot: training angles uniform in Theta_intra(delta)
    (eq. 6.2) with Gaussian joint noise (eq. 6.4) on the training angles; noise-free validation / test
    sets in Theta_intra(delta) (interpolation, dataloader 0) and Theta_extra(delta) (eq. 6.5,
    extrapolation, dataloader 1). Targets: end-effector positions.

    Args:
        robot, dof, urdf, end_link, root_link, tool: see :func:`make_robot`.
        train_size, val_size, test_size: numbers of samples.
        delta_deg: half-width of the training box in degrees.
        noise_deg: joint noise standard deviation in degrees.
        batch_size: samples per batch.
        seed: everything is generated from it.
        dtype: ``"float64"`` or ``"float32"``.
        cache_dir: if given, generated sets are saved there and loaded on the next run; the file is
            keyed by the robot's URDF content and every option that affects the data (see
            :meth:`cache_key`), so an edited URDF regenerates.
        streaming: generate training batches on the fly (:class:`StreamingRobotDataset`).
        shuffle: shuffle training samples (keep False for the thesis's in-order NLMS).

    Attributes:
        robot: the simulated robot (with the tool); nominal_robot: the same without the tool (the
            start of ``KBMIncremental(init="robot")``).
        split_names: names of the validation / test sets in the logged metrics (``val/interp_error``, ...).
    """

    split_names = ("interp", "extrap")
    error_unit = ("mm", 1000.0)  # positions in metres, final errors printed in mm

    def __init__(
        self,
        robot: str = "thesis_arm",
        dof: int = 6,
        urdf: str | None = None,
        end_link: str | None = None,
        root_link: str | None = None,
        train_size: int = 2187,
        val_size: int = 2000,
        test_size: int = 2000,
        delta_deg: float = 45.0,
        noise_deg: float = 2.0,
        batch_size: int = 512,
        seed: int = 0,
        dtype: str = "float64",
        cache_dir: str | None = None,
        streaming: bool = False,
        shuffle: bool = False,
        tool: float = 0.0,
    ):
        super().__init__()
        dt = dtype_from_name(dtype)
        self.save_hyperparameters()
        self.robot = make_robot(robot, dof, urdf, end_link, root_link, dt, tool)
        check_kbm_representable(self.robot)  # the tasks learn it with order-1 KBMs: refuse chains they cannot
        self.nominal_robot = make_robot(robot, dof, urdf, end_link, root_link, dt) if tool else self.robot
        self.delta = math.radians(delta_deg)
        self.noise = math.radians(noise_deg)

    @property
    def joint_box(self) -> tuple[float, float]:
        """The training box (for a deterministic feature map, see ``KBM.set_feature_map_box``)."""
        return (-self.delta, self.delta)

    def _generate(self):
        h = self.hparams
        g = torch.Generator().manual_seed(h.seed)
        dt, dof = self.robot.dtype, self.robot.dof
        sets = {}
        if not h.streaming:  # streamed training batches are generated in train_dataloader, never all at once
            theta = sample_intra(h.train_size, dof, self.delta, generator=g, dtype=dt)
            x = self.robot.position(joint_noise(theta, self.noise, generator=g) if self.noise > 0 else theta)
            sets["train"] = (theta, x)
        for name, n in (("val", h.val_size), ("test", h.test_size)):
            intra = sample_intra(n, dof, self.delta, generator=g, dtype=dt)
            extra = sample_extra(n, dof, self.delta, generator=g, dtype=dt)
            sets[name] = [(intra, self.robot.position(intra)), (extra, self.robot.position(extra))]
        return sets

    def cache_key(self) -> str:
        """Hex digest naming the cache file: the robot's URDF text and every data-shaping option.

        The URDF *content* is hashed, not its path, so editing the file (or another file at the same
        path) gives a new key; batch size and shuffling only change the loaders and are left out.
        """
        urdf = self.robot.urdf
        urdf_bytes = urdf.encode("utf-8") if isinstance(urdf, str) else bytes(urdf)
        options = {k: v for k, v in self.hparams.items() if k not in _NOT_IN_CACHE_KEY}
        options["urdf_sha256"] = hashlib.sha256(urdf_bytes).hexdigest()
        options["cache_version"] = CACHE_VERSION
        return hashlib.sha256(json.dumps(options, sort_keys=True, default=str).encode()).hexdigest()

    def setup(self, stage: str | None = None) -> None:
        if getattr(self, "_sets", None) is not None:
            return
        path = None
        if self.hparams.cache_dir:
            path = os.path.join(self.hparams.cache_dir, f"sim_{self.cache_key()[:16]}.pt")
            if os.path.exists(path):
                sets = self._load_cache(path)
                if sets is not None:
                    self._sets = sets
                    return
        self._sets = self._generate()
        if path:
            os.makedirs(self.hparams.cache_dir, exist_ok=True)
            tmp = f"{path}.{os.getpid()}.tmp"  # write then rename: another process never reads half a file
            torch.save(self._sets, tmp)
            os.replace(tmp, path)

    @staticmethod
    def _load_cache(path: str):
        """The cached sets (tensors only: ``weights_only=True``), or None after a warning if unreadable."""
        try:
            sets = torch.load(path, weights_only=True)
        except Exception as err:  # truncated or foreign file: regenerate rather than fail or trust it
            warnings.warn(
                f"ignoring the unreadable data cache {path!r} ({type(err).__name__}: {err}); regenerating", stacklevel=3
            )
            return None
        if not isinstance(sets, dict) or not {"val", "test"} <= set(sets):
            warnings.warn(
                f"ignoring the data cache {path!r}: it does not hold the expected sets; regenerating", stacklevel=3
            )
            return None
        return sets

    def train_dataloader(self):
        h = self.hparams
        if h.streaming:
            rank = self.trainer.global_rank if self.trainer else 0
            world = self.trainer.world_size if self.trainer else 1
            ds = StreamingRobotDataset(
                self.robot, h.train_size, h.batch_size, self.delta, self.noise, h.seed, rank, world
            )
            return DataLoader(ds, batch_size=None)
        return training_loader(
            TensorDataset(*self._sets["train"]), h.batch_size, self.trainer, shuffle=h.shuffle, seed=h.seed
        )

    def _eval_loaders(self, name):
        return [DataLoader(TensorDataset(*s), batch_size=4096) for s in self._sets[name]]

    def val_dataloader(self):
        return self._eval_loaders("val")

    def test_dataloader(self):
        return self._eval_loaders("test")

    def predict_dataloader(self):
        return [DataLoader(TensorDataset(s[0]), batch_size=4096) for s in self._sets["test"]]


def load_table(path: str, key: str | None = None) -> np.ndarray:
    """A 2-D numeric table from ``.npz`` / ``.npy`` / ``.csv`` / ``.txt`` / ``.mat`` (``key``: the array name).

    Raises:
        FileNotFoundError: no such file.
        ValueError: an unsupported extension, a file that cannot be read (truncated, corrupt or of
            another format: the message names the file), an ambiguous ``key``, or a table that is
            not 2-D or has no rows.
    """
    ext = os.path.splitext(path)[1].lower()
    if not os.path.exists(path):
        raise FileNotFoundError(f"data file {path!r} not found")
    if ext not in (".npz", ".npy", ".csv", ".txt", ".mat"):
        raise ValueError(f"unsupported data file type {ext!r}: use .npz, .npy, .csv, .txt or .mat")
    try:
        arr = np.asarray(_read_array(path, ext, key), dtype=np.float64)
    except (_KeyChoiceError, ImportError):
        raise
    except Exception as err:  # the readers' messages (e.g. "could not read bytes") do not name the file
        raise ValueError(
            f"could not read the data file {path!r} as {ext} ({type(err).__name__}: {err}); it may be truncated, "
            "corrupt or of another format: re-download or re-export it"
        ) from err
    if arr.ndim != 2:
        raise ValueError(f"expected a 2-D table in {path}, got shape {arr.shape}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(
            f"the data file {path!r} holds an empty table (shape {arr.shape}); expected one row per sample with "
            "the input and target columns: check that the file was written completely"
        )
    return arr


class _KeyChoiceError(ValueError):
    """The file was read, but ``key`` is missing or needed."""


def _pick(path: str, names, key: str | None) -> str:
    names = sorted(names)
    if key is None:
        if len(names) != 1:
            raise _KeyChoiceError(f"{path} holds arrays {names}: pass key=")
        return names[0]
    if key not in names:
        raise _KeyChoiceError(f"{path} has no array {key!r}; it holds {names}")
    return key


def _read_array(path: str, ext: str, key: str | None):
    """The file's array (``key`` picks one of a ``.npz`` / ``.mat``'s), before any shape checks."""
    if ext == ".npz":
        with np.load(path) as z:
            return z[_pick(path, z.files, key)]
    if ext == ".npy":
        return np.load(path)
    if ext == ".mat":
        from scipy.io import loadmat

        mat = {k: v for k, v in loadmat(path).items() if not k.startswith("__")}
        return mat[_pick(path, mat, key)]
    with warnings.catch_warnings():  # an empty file: numpy warns, load_table raises a clear error
        warnings.filterwarnings("ignore", message=".*input contained no data.*")
        return np.loadtxt(path, delimiter="," if ext == ".csv" else None, ndmin=2)


class FileDataModule(L.LightningDataModule):
    """Input / target columns of a table on disk, split into train / validation by a seeded permutation.

    The validation set is a random share of the rows, logged as ``val/random_error``
    (:attr:`split_names`): it is neither an interpolation nor an extrapolation set by construction.

    Args:
        path: ``.npz`` / ``.npy`` / ``.csv`` / ``.txt`` / ``.mat`` file.
        inputs, targets: column indices (e.g. joint angles and end-effector coordinates).
        key: array / variable name inside ``.npz`` or ``.mat``.
        val_fraction: share of rows held out (validation dataloader 0).
        input_scale: multiplies the inputs (e.g. ``pi / 180`` for degrees).
    """

    split_names = ("random",)
    error_unit = ("target units", 1.0)  # a file's targets: printed as logged

    def __init__(
        self,
        path: str,
        inputs: list[int],
        targets: list[int],
        key: str | None = None,
        val_fraction: float = 0.2,
        batch_size: int = 1024,
        seed: int = 0,
        dtype: str = "float64",
        input_scale: float = 1.0,
    ):
        super().__init__()
        self.save_hyperparameters()

    def setup(self, stage: str | None = None) -> None:
        h = self.hparams
        table = torch.from_numpy(load_table(h.path, h.key)).to(dtype_from_name(h.dtype))
        ncol = table.shape[1]
        for c in list(h.inputs) + list(h.targets):
            if not -ncol <= c < ncol:
                raise ValueError(f"column {c} out of range for a table with {ncol} columns")
        theta, x = table[:, list(h.inputs)] * h.input_scale, table[:, list(h.targets)]
        perm = torch.randperm(table.shape[0], generator=torch.Generator().manual_seed(h.seed))
        n_val = int(round(h.val_fraction * table.shape[0]))
        self.train_set = TensorDataset(theta[perm[n_val:]], x[perm[n_val:]])
        self.val_set = TensorDataset(theta[perm[:n_val]], x[perm[:n_val]])

    def train_dataloader(self):
        return training_loader(self.train_set, self.hparams.batch_size, self.trainer)

    def val_dataloader(self):
        return [DataLoader(self.val_set, batch_size=4096)]

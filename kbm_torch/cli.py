"""The ``kbm`` command: the main job, and Lightning's ``fit`` / ``validate`` / ``test`` / ``predict``.

    kbm --version                                                          # kbm_torch <version>
    kbm quickstart [--mlp-seconds 5] [--no-plot] [--out out/quickstart]   # needs no Lightning
    kbm reproduce fig6_3a [--quick] [--out train/results] [--seed 0]      # thesis ch. 6, from a checkout; --list
    kbm fit --config train/configs/quickstart.yaml [--trainer.max_epochs 1 ...]
    kbm validate --config train/configs/quickstart.yaml --ckpt_path <run>/checkpoints/<name>.ckpt
    kbm fit --config train/configs/quickstart.yaml --print_config          # the resolved config

Every command other than ``quickstart`` and ``reproduce`` goes to
:class:`lightning.pytorch.cli.LightningCLI` with any
``LightningModule`` as ``--model`` and any ``LightningDataModule`` as ``--data`` (``class_path`` +
``init_args``; the short names ``KBMBatchFit``, ``SimulatedRobotDataModule``, ... work too). The tasks
bring their own ``configure_optimizers`` (a no-op one for the closed-form ones), so the CLI adds no
``--optimizer`` / ``--lr_scheduler``. A logger's ``save_dir`` follows ``--trainer.default_root_dir``.

``strategy: ddp`` re-launches the command line of this process once per extra device, so it needs
a ``__main__`` entry point: the ``kbm`` console script or ``python -m kbm_torch.cli`` (not a notebook,
and not ``main(argv)`` called with arguments that differ from ``sys.argv``).
"""

from __future__ import annotations

import importlib
import os
import sys

LIGHTNING_COMMANDS = {
    "fit": "train a model (closed-form, incremental or gradient) on a datamodule",
    "validate": "evaluate on the validation sets (e.g. from --ckpt_path)",
    "test": "evaluate on the test sets",
    "predict": "predict on the datamodule's predict sets",
}
USAGE = "usage: kbm [-h] [-V] {quickstart,reproduce,fit,validate,test,predict} [options]"
NOT_A_CHECKOUT = (
    "kbm reproduce runs the thesis reproductions from a source checkout: cd into the kbm_torch "
    "repository (the directory with train/experiments/) and run it there; the installed package holds "
    "the library only"
)


def _help() -> str:
    rows = [
        (
            "quickstart",
            "the main job: the thesis's 6R arm from 2187 noise-free and noisy samples, KBM vs MLP and GP "
            "(no Lightning)",
        ),
        ("reproduce", "the thesis's experiments, ch. 6, as JSON + PNG, from a source checkout (kbm reproduce --list)"),
    ]
    rows += list(LIGHTNING_COMMANDS.items())
    lines = [USAGE, "", "Kinematic Bezier Maps: learn a robot's forward kinematics.", "", "commands:"]
    lines += [f"  {name:11s} {text}" for name, text in rows]
    lines += [
        "",
        "options:",
        "  -h, --help     show this help and exit",
        "  -V, --version  print the version (kbm_torch <version>) and exit",
        "",
        "Run 'kbm <command> --help' for a command's options. fit / validate / test / predict are",
        "Lightning's CLI (pip install 'kbm_torch[lightning]'); configs are in train/configs/, e.g.",
        "  kbm fit --config train/configs/quickstart.yaml",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run ``kbm <command> ...``; ``argv`` defaults to ``sys.argv[1:]``. Returns the exit status."""
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] in ("-h", "--help"):
        print(_help(), file=sys.stdout if args else sys.stderr)
        return 0 if args else 2
    if args[0] in ("-V", "--version"):
        print(version())
        return 0
    command = args[0]
    if command == "quickstart":
        from .quickstart import main as quickstart

        quickstart(args[1:])
        return 0
    if command == "reproduce":
        return _reproduce_module().main(args[1:])
    if command in LIGHTNING_COMMANDS or command.startswith("-"):  # e.g. kbm --config all.yaml fit
        _lightning_cli(command, None if argv is None else args)
        return 0
    print(f"{USAGE}\nkbm: error: unknown command {command!r} (run 'kbm --help')", file=sys.stderr)
    return 2


def version() -> str:
    """``kbm_torch <version>``, what ``kbm --version`` prints."""
    from . import __version__

    return f"kbm_torch {__version__}"


def checkout_root() -> str | None:
    """The source checkout whose ``train/experiments/`` holds the thesis reproductions, or ``None``.

    First the checkout this ``kbm_torch`` was imported from (a clone or an editable install), then the
    current directory and the directories above it (an installed ``kbm_torch`` run inside a clone).
    """
    package_root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    here = os.path.abspath(os.getcwd())
    candidates = [package_root, here]
    while os.path.dirname(here) != here:
        here = os.path.dirname(here)
        candidates.append(here)
    for root in candidates:
        if os.path.isfile(os.path.join(root, "train", "experiments", "__init__.py")):
            return root
    return None


def _reproduce_module():
    """``train.experiments.reproduce`` from :func:`checkout_root` (``SystemExit`` outside a checkout)."""
    root = checkout_root()
    if root is None:
        raise SystemExit(f"kbm reproduce: error: {NOT_A_CHECKOUT}")
    if root not in sys.path:
        sys.path.insert(0, root)
    experiments = importlib.import_module("train.experiments")
    found = os.path.dirname(os.path.abspath(experiments.__file__))
    if os.path.realpath(found) != os.path.realpath(os.path.join(root, "train", "experiments")):
        raise SystemExit(
            f"kbm reproduce: error: 'train.experiments' was imported from {found}, not from the checkout "
            f"{root}; run kbm reproduce from the repository root"
        )
    return importlib.import_module("train.experiments.reproduce")


def _lightning_cli(command: str, args: list[str] | None) -> None:
    """LightningCLI on ``args`` (``None``: ``sys.argv[1:]``, which keeps Lightning's DDP re-launch consistent)."""
    try:
        import lightning as L
        from lightning.pytorch import cli as lightning_cli
    except ImportError as err:
        raise SystemExit(f"kbm {command}: needs Lightning: pip install 'kbm_torch[lightning]' ({err})") from err
    if not getattr(lightning_cli, "_JSONARGPARSE_SIGNATURES_AVAILABLE", True):
        raise SystemExit("kbm: Lightning's CLI needs jsonargparse[signatures]: pip install 'kbm_torch[lightning]'")
    from . import lightning as _tasks  # registers the short class names (KBMBatchFit, ...); FinalErrors

    class KBMLightningCLI(lightning_cli.LightningCLI):
        def add_arguments_to_parser(self, parser):
            # CSVLogger / TensorBoardLogger write where the trainer's default_root_dir says (as Lightning's
            # default logger does), so one option moves the whole run.
            parser.link_arguments(
                "trainer.default_root_dir",
                "trainer.logger.init_args.save_dir",
                compute_fn=lambda root: os.getcwd() if root is None else root,
            )

        def instantiate_trainer(self, **kwargs):
            trainer = super().instantiate_trainer(**kwargs)
            # print the final validation errors (mm for positions) at the end, once
            if self.subcommand == "fit" and not any(isinstance(cb, _tasks.FinalErrors) for cb in trainer.callbacks):
                trainer.callbacks.append(_tasks.FinalErrors())
            return trainer

    KBMLightningCLI(
        L.LightningModule,
        L.LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        auto_configure_optimizers=False,  # the tasks configure their own (KBMBatchFit / KBMIncremental: a no-op one)
        save_config_kwargs={"overwrite": True},  # with logger: false the config lands in default_root_dir each run
        parser_kwargs={"prog": "kbm"},
        args=args,
    )
    from .lightning import close_process_group

    close_process_group()


if __name__ == "__main__":
    sys.exit(main())

"""The thesis's kinematics experiments from a clone: the same as ``kbm reproduce`` (see
kbm_torch/experiments/reproduce.py), e.g. ``python train/reproduce.py fig6_3a --quick``."""
import sys

from kbm_torch.experiments.reproduce import main

sys.exit(main())

"""The thesis's experiments from a clone: the same as ``kbm reproduce`` (see
train/experiments/reproduce.py), e.g. ``python train/reproduce.py fig6_3a --quick``.
Run as a script, this file's directory is on ``sys.path``: the reproductions import as ``experiments``."""

import sys

from experiments.reproduce import main

sys.exit(main())

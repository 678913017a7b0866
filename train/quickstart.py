"""The main job from a clone: the same as ``kbm quickstart`` (see kbm_torch/quickstart.py)."""

from kbm_torch.quickstart import main

main()

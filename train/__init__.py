"""The thesis reproductions and training configs of a source checkout (not part of the installed package).

``train.experiments`` is importable with the repository root on ``sys.path`` (pytest adds it, see
``[tool.pytest.ini_options] pythonpath`` in pyproject.toml; ``kbm reproduce`` finds the checkout itself).
The scripts in this directory import the package as ``experiments``, from their own directory.
"""

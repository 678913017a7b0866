"""Every ```python block of the docs site's guide pages runs, page by page in one namespace (a page's
later blocks build on its earlier ones), from a temporary working directory. A page whose code needs an
optional extra that is not installed is skipped with the missing module named."""

import glob
import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAGES = sorted(glob.glob(os.path.join(ROOT, "docs", "*.md")))
OPTIONAL = {"pinocchio", "roboticstoolbox", "lightning", "sklearn", "onnx", "onnxruntime", "gpytorch", "matplotlib"}


def python_blocks(path):
    with open(path, encoding="utf-8") as f:
        return re.findall(r"^```python\n(.*?)^```", f.read(), flags=re.S | re.M)


def test_the_guide_has_pages_with_code():
    assert len(PAGES) >= 8
    assert sum(bool(python_blocks(p)) for p in PAGES) >= 6


@pytest.mark.parametrize("page", [p for p in PAGES if python_blocks(p)], ids=os.path.basename)
def test_page_code_runs(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    scope: dict = {"__name__": "__docs__"}
    for i, block in enumerate(python_blocks(page)):
        try:
            exec(compile(block, f"{os.path.basename(page)}[block {i}]", "exec"), scope)
        except ModuleNotFoundError as err:
            if err.name and err.name.split(".")[0] in OPTIONAL:
                pytest.skip(f"{os.path.basename(page)} needs the optional {err.name!r}")
            raise

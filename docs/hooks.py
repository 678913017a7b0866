"""mkdocs hook: the notebooks of ``notebooks/`` (outside ``docs/``) become pages of the site.

They are added before mkdocs-jupyter's ``on_files`` (priority 100 > its default 0), which turns every
``notebooks/*.ipynb`` into a page rendered with its committed outputs (``execute: false``).
"""

from __future__ import annotations

import pathlib

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File, Files

ROOT = pathlib.Path(__file__).resolve().parents[1]


@event_priority(100)
def on_files(files: Files, config) -> Files:
    for path in sorted((ROOT / "notebooks").glob("*.ipynb")):
        files.append(
            File(
                f"notebooks/{path.name}",
                src_dir=str(ROOT),
                dest_dir=config["site_dir"],
                use_directory_urls=config["use_directory_urls"],
            )
        )
    return files

"""Execute the notebooks in place, so that the committed ones show their outputs and plots.

    python notebooks/execute.py                      # every notebooks/*.ipynb, in place
    python notebooks/execute.py tour 02_lightning_training.ipynb
    python notebooks/execute.py --check [names...]   # are the committed outputs in sync with the code?

Each notebook runs top to bottom in a fresh ``python3`` kernel (nbclient) whose working directory is
``notebooks/``, as when Jupyter opens it, from wherever this script is started. A cell that raises, or runs
longer than ``--timeout`` seconds, stops the run with a non-zero exit status and leaves the notebook unchanged.
Figures are stored as PNGs at 80 dpi with a 256-colour palette, without the "Software" tag; the notebook
metadata keep only the kernel spec, the language name and the SHA-256 of every code cell
(``kbm_torch_execute.code_sha256``), so that a cell edited after the last run is detected without running anything.

``--check`` executes a fresh copy of each committed notebook into a temporary directory (the committed file is
not written) and fails if the committed notebook's code cells are not the ones its outputs were made from (the
hashes), if a code cell lacks an execution count in top-to-bottom order, if an output is an error, a progress
bar or contains an absolute path (this checkout's, a home or temporary directory), or if the kinds of output of a cell (printed text, PNG
figure, displayed value) differ from the fresh run's. Numbers printed may differ run to run (timings, time
budgets), so the text itself is not compared.
"""

import argparse
import base64
import copy
import hashlib
import io
import os
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
META = "kbm_torch_execute"
KERNEL_ARGS = [  # IPython configuration of the kernel: small PNGs without the matplotlib version in them
    "--InlineBackend.figure_formats={'png'}",
    "--InlineBackend.rc={'figure.dpi': 80}",
    "--InlineBackend.print_figure_kwargs={'bbox_inches': 'tight', 'metadata': {'Software': None}}",
]


def notebook_paths(names=()):
    """The notebooks to run: every ``notebooks/*.ipynb`` if no names are given, else each name (a path, or a
    notebook in ``notebooks/`` with or without its ``.ipynb``)."""
    if not names:
        return sorted(os.path.join(HERE, f) for f in os.listdir(HERE) if f.endswith(".ipynb"))
    paths = []
    for name in names:
        for candidate in (name, os.path.join(HERE, name), os.path.join(HERE, name + ".ipynb")):
            if os.path.isfile(candidate) and candidate.endswith(".ipynb"):
                paths.append(os.path.abspath(candidate))
                break
        else:
            raise SystemExit(f"execute.py: no notebook {name!r} (looked in {HERE})")
    return paths


# The functions down to committed_problems take a notebook as nbformat reads it or as json.load does (the test
# reads them with json: importing nbformat there slows the notebooks' own code down in the same process).


def _source(cell):
    return cell["source"] if isinstance(cell["source"], str) else "".join(cell["source"])


def code_cells(nb):
    return [c for c in nb["cells"] if c["cell_type"] == "code"]


def code_hashes(nb):
    """SHA-256 of each code cell's source, in order."""
    return [hashlib.sha256(_source(c).encode()).hexdigest() for c in code_cells(nb)]


def output_kinds(cell):
    """What a code cell shows, as a sorted list: ``stdout`` for printed text, the MIME types of its displayed
    data (``image/png`` for a figure), ``result`` for the value of its last line. stderr (warnings, logs) is
    left out: it depends on the machine and the library versions."""
    kinds = set()
    for out in cell.get("outputs", []):
        if out["output_type"] == "stream" and out["name"] == "stdout":
            kinds.add("stdout")
        elif out["output_type"] == "display_data":
            kinds.update(m for m in out["data"] if m != "text/plain")
        elif out["output_type"] == "execute_result":
            kinds.add("result")
        elif out["output_type"] == "error":
            kinds.add("error")
    return sorted(kinds)


def _machine_paths():
    """This checkout's, this machine's home, temporary and Python directories, and the usual home and temporary
    directories of others (a path committed from another machine)."""
    paths = {ROOT, os.path.expanduser("~"), tempfile.gettempdir(), sys.prefix, "/home/", "/Users/", "/tmp/", "C:\\"}
    return sorted((p for p in paths if len(p) > 1), key=len, reverse=True)


def _text(value):
    return value if isinstance(value, str) else "".join(value)


def _output_text(out):
    if out["output_type"] == "stream":
        return _text(out["text"])
    if out["output_type"] == "error":
        return "\n".join(out["traceback"])
    return "\n".join(_text(v) for k, v in out.get("data", {}).items() if k.startswith("text/"))


def committed_problems(nb):
    """What is wrong with an executed notebook as committed (an empty list if nothing): outputs not made by
    a top-to-bottom run of exactly these code cells, errors, progress bars, absolute paths, metadata noise."""
    problems = []
    if nb["metadata"].get("kernelspec", {}).get("name") != "python3":
        problems.append("the kernelspec is not python3")
    cells = code_cells(nb)
    stored = nb["metadata"].get(META, {}).get("code_sha256")
    if stored is None:
        problems.append(f"not executed by notebooks/execute.py (no {META} metadata)")
    elif stored != code_hashes(nb):
        changed = [i for i, (a, b) in enumerate(zip(stored, code_hashes(nb))) if a != b]
        problems.append(
            f"the code changed since the outputs were made ({len(stored)} code cells then, {len(cells)} now; "
            f"code cells differing: {changed})"
        )
    counts = [c.get("execution_count") for c in cells]
    if counts != list(range(1, len(cells) + 1)):
        problems.append(f"execution counts {counts}, not 1..{len(cells)} in order")
    for i, cell in enumerate(cells):
        if "execution" in cell["metadata"]:
            problems.append(f"code cell {i}: timing metadata")
        for out in cell.get("outputs", []):
            text = _output_text(out)
            if out["output_type"] == "error":
                problems.append(f"code cell {i}: an error output ({out['ename']}: {out['evalue']})")
            if "\r" in text or "it/s]" in text:
                problems.append(f"code cell {i}: a progress bar in the output")
            for path in _machine_paths():
                if path in text:
                    problems.append(f"code cell {i}: the output contains the absolute path {path}")
    return problems


def small_png(b64):
    """An opaque base64 PNG with its colours reduced to a 256-entry palette (median cut; a few times smaller for
    shaded 3-D plots, differences of a few levels in rare pixels), if that is smaller; else ``b64`` itself."""
    try:
        from PIL import Image
    except ImportError:  # Pillow comes with matplotlib; without it the figures stay as they are
        return b64
    raw = base64.b64decode(b64)
    image = Image.open(io.BytesIO(raw))
    if image.mode == "RGBA" and image.getextrema()[3][0] < 255:
        return b64  # transparent pixels: keep them
    quantized = image.convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT, kmeans=2, dither=Image.Dither.NONE)
    buffer = io.BytesIO()
    quantized.save(buffer, "PNG", optimize=True)
    small = base64.b64encode(buffer.getvalue()).decode()
    if b64.endswith("\n"):
        small += "\n"
    return small if len(small) < len(b64) else b64


def execute(nb, timeout):
    """Run ``nb`` (modified in place) top to bottom in a fresh kernel in ``notebooks/``; raises on an error."""
    import nbformat
    from nbclient import NotebookClient

    for cell in code_cells(nb):
        cell.outputs, cell.execution_count = [], None
        cell.metadata.pop("execution", None)
    client = NotebookClient(
        nb,
        timeout=timeout,
        kernel_name="python3",
        resources={"metadata": {"path": HERE}},
        record_timing=False,
        extra_arguments=KERNEL_ARGS,
    )
    client.execute()
    for cell in code_cells(nb):  # one stream output for consecutive prints, as Jupyter shows them
        merged = []
        for out in cell.outputs:
            if merged and out.output_type == "stream" == merged[-1].output_type and out.name == merged[-1].name:
                merged[-1].text += out.text
            else:
                merged.append(out)
        cell.outputs = merged
        for out in merged:
            if "image/png" in out.get("data", {}):
                out.data["image/png"] = small_png(out.data["image/png"])
    nb.metadata = nbformat.from_dict(
        {
            "kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
            "language_info": {"name": "python"},
            META: {"code_sha256": code_hashes(nb)},
        }
    )
    return nb


def run(path, timeout):
    import nbformat
    from nbclient.exceptions import CellExecutionError, CellTimeoutError

    nb = nbformat.read(path, as_version=4)
    try:
        execute(nb, timeout)
    except (CellExecutionError, CellTimeoutError) as e:
        print(f"{os.path.basename(path)}: FAILED, left unchanged\n{e}", file=sys.stderr)
        return False
    problems = committed_problems(nb)
    if problems:  # e.g. an absolute path printed: fix the cell, not the stored output
        print(f"{os.path.basename(path)}: not written:\n  " + "\n  ".join(problems), file=sys.stderr)
        return False
    nbformat.validate(nb)
    nbformat.write(nb, path)
    return True


def check(path, timeout, out_dir):
    """Execute a fresh copy of the committed notebook into ``out_dir`` and compare; the list of problems."""
    import nbformat
    from nbclient.exceptions import CellExecutionError, CellTimeoutError

    name = os.path.basename(path)
    committed = nbformat.read(path, as_version=4)
    problems = committed_problems(committed)
    fresh = copy.deepcopy(committed)
    try:
        execute(fresh, timeout)
    except (CellExecutionError, CellTimeoutError) as e:
        return [*problems, f"the fresh run failed: {e}"]
    finally:
        nbformat.write(fresh, os.path.join(out_dir, name))
    if [c.source for c in code_cells(fresh)] != [c.source for c in code_cells(committed)]:
        problems.append("the executed code cells are not the committed ones")
    for i, (a, b) in enumerate(zip(code_cells(committed), code_cells(fresh))):
        if output_kinds(a) != output_kinds(b):
            problems.append(f"code cell {i}: committed outputs {output_kinds(a)}, a fresh run gives {output_kinds(b)}")
    return problems


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("names", nargs="*", help="notebooks (default: all in notebooks/)")
    parser.add_argument("--check", action="store_true", help="execute fresh copies and compare, write nothing")
    parser.add_argument("--timeout", type=float, default=600, help="seconds per cell (default 600)")
    args = parser.parse_args(argv)
    paths = notebook_paths(args.names)
    if not args.check:
        ok = [run(p, args.timeout) for p in paths]
        for p, good in zip(paths, ok):
            print(f"{os.path.basename(p)}: {'executed' if good else 'FAILED'}")
        return 0 if all(ok) else 1
    out_dir = tempfile.mkdtemp(prefix="kbm_notebooks_")
    failed = 0
    for p in paths:
        problems = check(p, args.timeout, out_dir)
        failed += bool(problems)
        print(f"{os.path.basename(p)}: " + ("in sync" if not problems else "OUT OF SYNC\n  " + "\n  ".join(problems)))
    print(f"fresh runs in {out_dir}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

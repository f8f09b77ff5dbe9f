"""Shared by the make_*.py scripts: build a notebook from (kind, source) cells and execute it
(needs nbformat, nbclient, ipykernel). Cells run with notebooks/ as the working directory."""

import os
import shutil
import subprocess
import sys

import nbformat
from nbclient import NotebookClient


def _formatted(source: str) -> str:
    """A code cell as ``ruff format`` writes it (the suite checks the committed notebooks with
    it), or as given where ruff is not installed."""
    ruff = shutil.which("ruff") or shutil.which("ruff", path=os.path.dirname(sys.executable))
    if ruff is None:
        return source
    # a path inside the repository, so that ruff reads its settings from pyproject.toml
    name = os.path.join(os.path.dirname(os.path.abspath(__file__)), "cell.py")
    res = subprocess.run([ruff, "format", "--stdin-filename", name, "-"], input=source, capture_output=True, text=True)
    return res.stdout.rstrip("\n") if res.returncode == 0 else source


def build_and_run(cells: list[tuple[str, str]], out: str, timeout: int = 900) -> None:
    nb = nbformat.v4.new_notebook()
    nb.cells = [
        nbformat.v4.new_markdown_cell(s) if k == "md" else nbformat.v4.new_code_cell(_formatted(s)) for k, s in cells
    ]
    here = os.path.dirname(os.path.abspath(__file__))
    NotebookClient(nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": here}}).execute()
    nbformat.write(nb, out)
    print(f"wrote {out}")

"""Shared by the make_*.py scripts: build a notebook from (kind, source) cells and execute it
(needs nbformat, nbclient, ipykernel). Cells run with notebooks/ as the working directory."""

import os

import nbformat
from nbclient import NotebookClient


def build_and_run(cells: list[tuple[str, str]], out: str, timeout: int = 900) -> None:
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_markdown_cell(s) if k == "md" else nbformat.v4.new_code_cell(s) for k, s in cells]
    here = os.path.dirname(os.path.abspath(__file__))
    NotebookClient(nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": here}}).execute()
    nbformat.write(nb, out)
    print(f"wrote {out}")

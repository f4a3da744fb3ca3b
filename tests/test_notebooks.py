"""Every notebook runs top to bottom (at the small sizes its parameter cell takes under the tests)."""

import os
from pathlib import Path

import pytest

NB = Path(__file__).resolve().parents[1] / "notebooks"


def test_notebooks_are_generated_from_make_notebooks():
    """The committed .ipynb files are what notebooks/make_notebooks.py writes (no hand edits drift)."""
    import json
    import subprocess
    import sys
    import tempfile

    import nbformat

    with tempfile.TemporaryDirectory() as d:
        code = (NB / "make_notebooks.py").read_text().replace('HERE = Path(__file__).resolve().parent',
                                                                f'HERE = Path({d!r})')
        subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
        for p in sorted(NB.glob("*.ipynb")):
            fresh = nbformat.read(Path(d) / p.name, as_version=4)
            mine = nbformat.read(p, as_version=4)
            assert [c.source for c in fresh.cells] == [c.source for c in mine.cells], p.name
        assert json.loads((Path(d) / "01_peach_case_study.ipynb").read_text())["nbformat"] == 4


@pytest.mark.parametrize("name", sorted(p.name for p in NB.glob("*.ipynb")))
def test_notebook_runs(name):
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(NB / name, as_version=4)
    os.environ["JAXGRASP_NOTEBOOK_SMALL"] = "1"
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(NB)}}).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors

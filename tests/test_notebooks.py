"""The notebooks in ``notebooks/``: committed clean. (Executing them is nbmake's job: ``--nbmake`` in the pytest
options collects every ``notebooks/*.ipynb`` and runs it top to bottom; a failing cell fails that test.)"""

from pathlib import Path

import nbformat
import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def test_there_are_notebooks():
    assert len(NOTEBOOKS) >= 3, NOTEBOOKS


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_committed_without_outputs(path):
    """Outputs belong to a run, not to the repository (they would also go stale): clear them before committing."""
    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, "no code cells"
    dirty = [i for i, c in enumerate(nb.cells) if c.cell_type == "code" and (c.outputs or c.execution_count)]
    assert not dirty, f"{path.name}: cells {dirty} hold outputs; clear them (jupyter nbconvert --clear-output)"
    assert nb.metadata.get("kernelspec", {}).get("name") == "python3"

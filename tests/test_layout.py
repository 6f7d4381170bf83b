"""The package layout that CONTRIBUTING.md's table states is the one the code has: each folder imports only the
parts of voxdet_jax its row allows (lazy imports inside functions included, so no import circle can hide there),
and the JAX-free parts import no JAX, Flax, optax, orbax or chex."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "voxdet_jax"
HEAVY = {"jax", "jaxlib", "flax", "optax", "orbax", "chex", "torch"}


def _table() -> list[tuple[list[str], set[str] | None]]:
    """Rows of the table after ``<!-- layout-table -->``: (units, allowed voxdet_jax units; None = everything).

    A unit is a top-level module or folder of the package (``ops``, ``losses``, ...). The third column lists the
    allowed units, ``nothing``, ``everything`` or ``all of the above`` (every unit of the rows above) plus more.
    """
    text = (ROOT / "CONTRIBUTING.md").read_text()
    lines = text.split("<!-- layout-table -->", 1)[1].strip().splitlines()
    rows, above = [], []
    for line in lines:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells[0] == "folder" or set(cells[0]) <= {"-", " "}:
            continue
        units = sorted({_unit_of_path(p.removeprefix("voxdet_jax/")) for p in re.findall(r"`([^`]+)`", cells[0])})
        allowed_cell = cells[2]
        if allowed_cell == "everything":
            allowed = None
        else:
            allowed = set(re.findall(r"`([a-z_]+)`", allowed_cell))
            if "all of the above" in allowed_cell:
                allowed |= set(above)
        rows.append((units, allowed))
        above.extend(units)
    return rows


def _unit_of_path(p: str) -> str:
    """``ops/`` -> ``ops``; ``losses.py`` -> ``losses``; ``commands/`` -> ``commands``."""
    return p.removesuffix(".py").split("/")[0]


def _unit(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _imports(path: Path) -> tuple[set[str], set[str]]:
    """(voxdet_jax units, heavy third-party packages) imported anywhere in ``path``."""
    own, heavy = set(), set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        for n in names:
            if n.startswith("voxdet_jax."):
                own.add(_unit(n))
            elif n.split(".")[0] in HEAVY:
                heavy.add(n.split(".")[0])
    return own, heavy


def _modules_of(unit: str) -> list[Path]:
    folder = PACKAGE / unit
    return sorted(folder.rglob("*.py")) if folder.is_dir() else [PACKAGE / f"{unit}.py"]


ROWS = _table()


def test_table_covers_every_part_of_the_package():
    listed = {u for units, _ in ROWS for u in units}
    present = {p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__"}
    present |= {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert present == listed, f"in the package but not in the table: {present - listed}; stale: {listed - present}"


@pytest.mark.parametrize("units,allowed", ROWS, ids=lambda v: ",".join(v) if isinstance(v, list) else None)
def test_each_part_imports_only_what_its_row_allows(units, allowed):
    if allowed is None:
        return
    for unit in units:
        for path in _modules_of(unit):
            own, _ = _imports(path)
            bad = own - allowed - {unit}
            assert not bad, (
                f"{path.relative_to(ROOT)} imports voxdet_jax.{sorted(bad)}; its row allows {sorted(allowed)}"
            )


@pytest.mark.parametrize("unit", ["choices", "io_utils", "configs", "data", "instance_metrics"])
def test_jax_free_parts_import_no_jax(unit):
    for path in _modules_of(unit):
        _, heavy = _imports(path)
        assert not heavy, f"{path.relative_to(ROOT)} imports {sorted(heavy)}"


def test_train_workdir_is_jax_free():
    """The CLI validates work directories with it before JAX is imported."""
    _, heavy = _imports(PACKAGE / "train" / "workdir.py")
    assert not heavy

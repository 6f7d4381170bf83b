"""Shared test helpers.

Official torch fixtures live in ``../shared/fixtures/torch_official`` (relative to the repository root) or in
``$VOXDET_FIXTURES``. Without them tests skip with a message; under CI (``CI=true``) a missing fixture fails,
so parity can never silently stop being tested.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]

# One persistent XLA compilation cache for the whole test session (and the subprocesses tests start): the
# suite is dominated by compiling small models, and many tests compile the same programs.
_CACHE = os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(REPO_ROOT / ".pytest_cache" / "jax"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

# Tests run small shapes, where XLA:CPU's code generation is most of the time and the run itself is
# milliseconds: compile without LLVM's expensive passes (a test compiling the tiny model's train step went from
# 113 s to 64 s), with the classic loop emitters (the tiny train step's compile a further ~30 % shorter) and
# single-threaded codegen (two test workers already fill the two cores). No fast-math: float results differ from
# the default flags only by rounding. Benchmarks and experiments never see these flags.
# VOXDET_TEST_FULL_OPT=1 turns them off. Appended, so a test's own XLA_FLAGS (device count) keep them.
TEST_XLA_FLAGS = (
    "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
    " --xla_cpu_use_fusion_emitters=false --xla_cpu_parallel_codegen_split_count=1"
)
if os.environ.get("VOXDET_TEST_FULL_OPT", "") != "1" and TEST_XLA_FLAGS not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + TEST_XLA_FLAGS).strip()


# The files that take longest on the 2-core CI machine (``--durations``), longest first. They are handed out first
# (``--no-loadscope-reorder`` in pyproject.toml keeps this order; pytest-xdist would otherwise start the files with
# the most tests first, leaving these one-to-three-test files for the end), so that ``--dist loadfile``'s two
# workers finish together instead of one running a long file alone at the end. Only the order changes.
# Per file, from the --durations of the last fresh-clone CI run (2-core machine, quiet): test_sharding ~230 s,
# notebook 04 ~160 s, test_train ~145 s, test_camera_train ~120 s, notebook 02 ~95 s, test_parity_cli ~80 s,
# test_voxdet_lidar ~80 s, test_cli_validation ~40 s, test_distributed ~35 s, notebook 03 ~35 s.
LONG_FILES_FIRST = (
    "tests/train/test_sharding.py",
    "notebooks/04_camera_lifting.ipynb",
    "tests/train/test_train.py",
    "tests/train/test_camera_train.py",
    "notebooks/02_train_voxdet_l.ipynb",
    "tests/porting/test_parity_cli.py",
    "tests/models/test_voxdet_lidar.py",
    "tests/commands/test_cli_validation.py",
    "tests/train/test_distributed.py",
    "notebooks/03_porting_parity.ipynb",
    "tests/nn/test_head.py",
    "notebooks/01_voxnt_free_lunch.ipynb",
    "tests/train/test_compile_cache.py",
    "tests/experiments/test_torch_head.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {path: i for i, path in enumerate(LONG_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))  # stable: the rest keep their order


def fixtures_dir() -> Path:
    """The folder holding the official ``*.npz`` fixtures."""
    env = os.environ.get("VOXDET_FIXTURES")
    if env:
        return Path(env)
    return REPO_ROOT.parent / "shared" / "fixtures" / "torch_official"


def in_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


def load_fixture(name: str) -> dict[str, np.ndarray]:
    """Load ``NAME.npz`` as a dict of arrays (``meta`` parsed from ``meta_json``); skip (or fail in CI)."""
    path = fixtures_dir() / f"{name}.npz"
    if not path.exists():
        msg = f"official fixture {path} not found (set VOXDET_FIXTURES)"
        if in_ci():
            pytest.fail(msg)
        pytest.skip(msg)
    with np.load(path, allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    if "meta_json" in out:
        out["meta"] = json.loads(str(out.pop("meta_json")))
    return out


@pytest.fixture
def official():
    """``official("voxnt")`` -> dict of the fixture's arrays."""
    return load_fixture


def torch_or_skip():
    """Import torch, or skip (fail under CI, where torch is part of the test extra)."""
    try:
        import torch
    except ImportError:
        if in_ci():
            pytest.fail("torch is not installed but CI=true (the test extra installs torch==2.13.0)")
        pytest.skip("torch not installed")
    return torch


def optional_import(name: str, reason: str):
    """Import an optional module for a live check, or skip with ``reason`` and the error -- on ANY import failure
    (a torchvision built for another torch raises ``RuntimeError`` at import, not ``ImportError``)."""
    import importlib

    try:
        return importlib.import_module(name)
    except Exception as err:  # noqa: BLE001 - whatever stops the import, the optional check cannot run
        pytest.skip(f"{reason} ({type(err).__name__}: {err})")


def to_channels_last(a):
    """torch ``(N, C, ...)`` -> ``(N, ..., C)`` as NumPy."""
    return np.moveaxis(np.asarray(a), 1, -1)


def to_channels_first(a):
    """``(N, ..., C)`` -> torch ``(N, C, ...)`` as NumPy."""
    return np.moveaxis(np.asarray(a), -1, 1)


def assert_close(name, got, want, rtol, atol):
    """``assert_allclose`` with a shape check and the max error in the message."""
    got, want = np.asarray(got), np.asarray(want)
    assert got.shape == want.shape, f"{name}: shape {got.shape} != {want.shape}"
    err = float(np.max(np.abs(got - want)))
    np.testing.assert_allclose(got, want, rtol=rtol, atol=atol, err_msg=f"{name}: max|err| {err:.3g}")

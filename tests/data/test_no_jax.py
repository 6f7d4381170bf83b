"""The data layer never imports JAX: every ``voxdet_jax.data`` module, and a grain pipeline with a worker process,
in interpreters where ``import jax`` fails.

grain itself imports JAX when it can (``grain/_src/core/tree_lib.py`` and ``profiler.py`` try ``import jax``, and
fall back when it fails), so wherever grain is loaded ``"jax" in sys.modules`` says nothing about our code. The
tests therefore block JAX (a ``jax`` package first on ``PYTHONPATH`` that raises ``ImportError``, inherited by
grain's worker processes): any import of JAX by ``voxdet_jax.data`` then fails the import or the pipeline. Modules
that do not load grain are also checked without blocking: ``"jax" not in sys.modules``.
"""

from __future__ import annotations

import os
import pkgutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import voxdet_jax.data

REPO_ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
DATA_MODULES = sorted(f"voxdet_jax.data.{m.name}" for m in pkgutil.iter_modules(voxdet_jax.data.__path__))


@pytest.fixture(scope="module")
def no_jax_env(tmp_path_factory):
    """Environment whose ``PYTHONPATH`` starts with a ``jax`` package that refuses to import."""
    shim = tmp_path_factory.mktemp("no_jax")
    (shim / "jax").mkdir()
    (shim / "jax" / "__init__.py").write_text('raise ImportError("jax is blocked in this test")\n')
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(shim), str(REPO_ROOT), str(HERE)])
    return env


def _python(code: str, env: dict) -> list[str]:
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.split()


def test_data_modules_are_found():
    assert {"voxdet_jax.data.pipeline", "voxdet_jax.data.scene_bank", "voxdet_jax.data.synthetic"} <= set(DATA_MODULES)


@pytest.mark.parametrize("module", DATA_MODULES)
def test_module_imports_without_jax(module, no_jax_env):
    code = f"import sys, {module}; print('jax' in sys.modules, 'grain' in sys.modules)"
    assert _python(code, no_jax_env)[0] == "False"  # imported although JAX cannot be
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO_ROOT), str(HERE)]))
    jax_loaded, grain_loaded = _python(code, env)
    if grain_loaded == "False":  # with grain, JAX comes in through grain's own optional imports (module docstring)
        assert jax_loaded == "False"


def report_record(index: int) -> dict:
    """A record whose labels say whether JAX is loaded in the process that made it (module level: picklable)."""
    labels = np.zeros((16, 16, 8), np.uint8)
    labels[0, 0, 0] = "jax" in sys.modules
    labels[0, 0, 1] = os.getpid() != int(os.environ["VOXDET_TEST_PARENT_PID"])
    return {"labels": labels, "points": np.zeros((0, 4), np.float32)}


def test_grain_worker_runs_without_jax(no_jax_env):
    code = """
import os, sys
os.environ["VOXDET_TEST_PARENT_PID"] = str(os.getpid())
from voxdet_jax.data import pipeline as P
from test_no_jax import report_record
cfg = P.PipelineConfig(batch_size=1, max_points=8, point_cloud_range=(0.0, -25.6, -2.0, 3.2, -22.4, -0.4),
                       occ_size=(16, 16, 8), shuffle=False, num_epochs=1, worker_count=1, read_threads=2)
batches = list(P.InputPipeline(P.GeneratorSource(report_record, 3, name="report"), cfg))
print(len(batches), *(int(b["labels"][0, 0, 0, 0]) for b in batches), *(int(b["labels"][0, 0, 0, 1]) for b in batches),
      "jax" in sys.modules)
"""
    # 3 batches; JAX loaded in the worker: 0 0 0; made in another process: 1 1 1; JAX in the parent: False
    assert _python(code, no_jax_env) == ["3", "0", "0", "0", "1", "1", "1", "False"]

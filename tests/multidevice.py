"""Helpers for the tests that run train steps in fresh Python processes (multi-device meshes, jax.distributed,
PYTHONHASHSEED): XLA_FLAGS must be set before JAX starts, so each scenario is a ``python -c`` script.

``COMMON`` is prepended to every script: the small model of these tests (8 channels, one aggregation layer,
32x32x16 labels) and a random batch with a road slab, a car and an ignored corner. The subprocesses inherit the
session's ``JAX_COMPILATION_CACHE_DIR`` (``tests/conftest.py``).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

COMMON = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    import jax
    from voxdet_jax.configs import apply_overrides, get_experiment
    from voxdet_jax.train.loop import build_run
    from voxdet_jax.train.step import put_batch

    OVERRIDES = [
        "model.label_shape=(32,32,16)", "model.point_cloud_range=(0,-6.4,-2,12.8,6.4,4.4)",
        "model.channels=8", "model.num_groups=2", "model.head_channels=8", "model.num_inst_layer=1",
        "model.drop_path_rate=0.0", "data.batch_size=4", "train.steps=10",
        "data.label_downsample=2", "train.max_lr=3e-3",  # as before issue 18's main-job preset (same programs)
    ]

    def make_batch(b=4, p=512, seed=0):
        rng = np.random.default_rng(seed)
        labels = rng.integers(0, 20, (b, 32, 32, 16)).astype(np.uint8)
        labels[:, :, :, :4] = 9   # a road slab
        labels[:, 5:9, 5:9, 4:8] = 1   # a car
        labels[:, 20:, 20:, 10:] = 255
        grid_ind = np.stack([rng.integers(0, 16, (b, p)), rng.integers(0, 16, (b, p)), rng.integers(0, 8, (b, p))], -1)
        points = rng.normal(size=(b, p, 6)).astype(np.float32)
        mask = np.arange(p)[None] < rng.integers(p // 2, p, (b, 1))
        return {"points": points, "grid_ind": grid_ind.astype(np.int32), "point_mask": mask, "labels": labels}
    """
)

FOUR_DEVICES = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}


def script_env(env_extra: dict | None = None) -> dict:
    env = dict(os.environ)
    extra = dict(env_extra or {})
    if "XLA_FLAGS" in extra:  # keep the session's flags (tests/conftest.py) beside the scenario's
        extra["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + extra["XLA_FLAGS"]).strip()
    env.update(extra)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def start(script: str, env_extra: dict | None = None) -> subprocess.Popen:
    """Start ``COMMON + script`` in a fresh interpreter (stdout/stderr captured)."""
    return subprocess.Popen(
        [sys.executable, "-c", COMMON + textwrap.dedent(script)],
        env=script_env(env_extra),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def finish(procs: list[subprocess.Popen], timeout: int = 900) -> list[dict]:
    """Wait for ``procs``; the JSON object each printed last. A failure or timeout kills the others and raises."""
    results = []
    try:
        for p in procs:
            try:
                out, err = p.communicate(timeout=timeout)
            except subprocess.TimeoutExpired:
                raise AssertionError(f"subprocess timed out after {timeout} s") from None
            if p.returncode != 0:
                raise AssertionError(f"subprocess failed ({p.returncode}):\n{out[-3000:]}\n{err[-6000:]}")
            results.append(json.loads(out.strip().splitlines()[-1]))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    return results


def run(script: str, env_extra: dict | None = None, timeout: int = 900) -> dict:
    """``COMMON + script`` in a fresh interpreter; the JSON object it printed last."""
    return finish([start(script, env_extra)], timeout)[0]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]

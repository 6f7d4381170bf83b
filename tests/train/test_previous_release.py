"""A work directory written by the previous release (tests/assets/previous_release, see its README) restores with
today's code: its config.json (no ``model.kind``, ``data.gt_refine``) and its orbax checkpoint give the same model
outputs as the old code did (unverified, with a warning: it has no checksums)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from voxdet_jax.configs import ExperimentConfig

ASSET = Path(__file__).resolve().parents[1] / "assets" / "previous_release"


def test_config_json_loads_with_its_old_keys():
    d = json.loads((ASSET / "workdir" / "config.json").read_text())
    assert "kind" not in d["model"] and "gt_refine" in d["data"]  # the old spelling, as written then
    cfg = ExperimentConfig.from_dict(d)
    assert cfg.train.gt_refine is False and cfg.model.channels == 8 and cfg.model.label_shape == (16, 16, 8)


def test_checkpoint_restores_to_the_same_outputs(tmp_path):
    from voxdet_jax.porting.convert import load_workdir_model
    from voxdet_jax.train.checkpoint import UnverifiedCheckpointWarning

    workdir = tmp_path / "workdir"
    shutil.copytree(ASSET / "workdir", workdir)  # the asset stays untouched whatever restore writes
    with pytest.warns(UnverifiedCheckpointWarning, match="step 0 .* no recorded checksums.* restored unverified"):
        model, exp, meta = load_workdir_model(workdir, which="latest")  # written before checksums were recorded
    assert exp.name == "old_release_tiny" and int(meta["step"]) == 0
    ref = np.load(ASSET / "reference.npz")
    forward = nnx.jit(lambda m, points, grid_ind: m(points, grid_ind))  # one compile, not op-by-op dispatch
    out = forward(model, jnp.asarray(ref["points"]), jnp.asarray(ref["grid_ind"]))
    np.testing.assert_allclose(np.asarray(out["logits"]), ref["logits"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out["offsets"]), ref["offsets"], rtol=1e-5, atol=1e-5)
    assert not np.allclose(ref["logits"], 0) and pytest.approx(0) != float(np.abs(ref["offsets"]).sum())

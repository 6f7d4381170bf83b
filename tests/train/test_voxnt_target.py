"""The instance-aware VoxNT target as a training switch (``train.voxnt_target``, issue 21): the targets, the data
it asks for, and the train step tracing with it on the tiny model (lowered, not compiled)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_run import TINY

from voxdet_jax.configs import apply_overrides, get_experiment
from voxdet_jax.ops import voxnt
from voxdet_jax.train import data as data_lib
from voxdet_jax.train import step as step_lib


def touching_cars(b: int = 1, shape=(32, 32, 16)) -> tuple[np.ndarray, np.ndarray]:
    """Road, and two cars parked nose to tail along x (voxels 4..11 and 12..19): one class run, two instances."""
    labels = np.zeros((b, *shape), np.uint8)
    labels[..., :3] = 9
    labels[:, 4:20, 10:14, 3:7] = 1
    inst = np.zeros(labels.shape, np.int32)
    inst[:, 4:12, 10:14, 3:7], inst[:, 12:20, 10:14, 3:7] = 1, 2
    return labels, inst


def test_instance_target_separates_touching_cars_and_keeps_the_refinement():
    labels, inst = touching_cars()
    lab, ins = jnp.asarray(labels), jnp.asarray(inst)
    t_rel, off_rel = step_lib._targets(lab, True)
    t_inst, off_inst = step_lib._targets(lab, True, ins, "instance")
    np.testing.assert_array_equal(np.asarray(t_inst), np.asarray(t_rel))  # refinement on the released runs
    want = voxnt.official_offsets(voxnt.instance_run_lengths(labels, inst))
    np.testing.assert_array_equal(np.asarray(off_inst), np.asarray(want))
    x_plus = np.asarray(off_inst)[0, 4:20, 11, 4, 0] * 32  # official normalisation: R / X
    np.testing.assert_allclose(x_plus, [*range(8, 0, -1)] * 2)
    np.testing.assert_allclose(np.asarray(off_rel)[0, 4:20, 11, 4, 0] * 32, range(16, 0, -1))
    differs = np.any(np.asarray(off_inst) != np.asarray(off_rel), axis=-1)[0]
    assert differs.any() and not differs[labels[0] != 1].any()  # only the cars' targets change
    with pytest.raises(ValueError, match="needs the ground-truth 'instances'"):
        step_lib._targets(lab, True, None, "instance")
    with pytest.raises(ValueError, match="voxnt_target must be one of"):
        dataclasses.replace(step_lib.StepConfig(2, (1.0, 1.0), None), voxnt_target="paper")


def test_data_asks_for_instances_only_for_the_instance_target():
    cfg = apply_overrides(get_experiment("tiny_synthetic"), TINY)
    inst = apply_overrides(cfg, ["train.voxnt_target=instance"])
    assert not data_lib.pipeline_config(cfg, train=True).with_instances
    assert data_lib.pipeline_config(inst, train=True).with_instances
    assert not data_lib.pipeline_config(inst, train=False).with_instances  # validation scores semantics only
    camera = apply_overrides(get_experiment("tiny_camera_smoke"), ["train.voxnt_target=instance"])
    with pytest.raises(ValueError, match="voxnt_target='instance' needs ground-truth instance ids"):
        data_lib.pipeline_config(camera, train=True)
    with pytest.raises(ValueError, match="train.voxnt_target"):
        apply_overrides(cfg, ["train.voxnt_target=instances"])


def test_train_step_traces_with_the_instance_target():
    from voxdet_jax.train.loop import build_run

    cfg = apply_overrides(get_experiment("tiny_synthetic"), [*TINY, "train.voxnt_target=instance"])
    run = build_run(cfg, devices=jax.devices()[:1], abstract=True)
    assert run.step_cfg.voxnt_target == "instance"
    labels, inst = touching_cars()
    p = cfg.data.max_points
    batch = {
        "points": jax.ShapeDtypeStruct((1, p, 6), jnp.float32),
        "grid_ind": jax.ShapeDtypeStruct((1, p, 3), jnp.int32),
        "point_mask": jax.ShapeDtypeStruct((1, p), jnp.bool_),
        "labels": jax.ShapeDtypeStruct(labels.shape, jnp.uint8),
        "instances": jax.ShapeDtypeStruct(inst.shape, jnp.int32),
    }
    traced = run.train_step.trace(run.state, batch)
    assert traced.out_info[1]["loss"].shape == ()
    # the instance ids reach the program (the regression targets read them): their input is used by some equation
    jaxpr = traced.jaxpr.jaxpr
    flat_batch = jax.tree_util.tree_flatten_with_path((run.state, batch))[0]
    (pos,) = [i for i, (path, _) in enumerate(flat_batch) if "instances" in jax.tree_util.keystr(path)]
    var = jaxpr.invars[pos]
    assert any(var in eqn.invars for eqn in _eqns(jaxpr))


def _eqns(jaxpr):
    """Every equation of ``jaxpr`` and of the jaxprs nested in its equations' parameters."""
    for eqn in jaxpr.eqns:
        yield eqn
        for param in eqn.params.values():
            inner = getattr(param, "jaxpr", param)
            if hasattr(inner, "eqns"):
                yield from _eqns(inner)

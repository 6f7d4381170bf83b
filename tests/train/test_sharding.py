"""Data-parallel and spatially sharded steps on 4 fake CPU devices equal the single-device step.

Both scenarios run in one fresh subprocess (XLA_FLAGS must be set before JAX starts) and share its single-device
reference: one batch of 4 samples, one model, ``loss_and_grads`` on 1 device, on a ``data=4`` mesh and on a
``data=2 x spatial=2`` mesh (the X axis of the labels and logits split in two), plus ``eval_step`` on 1 device and
on the spatial mesh. The two jax.distributed processes are in ``test_distributed.py``.
"""

from __future__ import annotations

import numpy as np
import pytest
from multidevice import FOUR_DEVICES, run

SCRIPT = """
    import time
    import optax
    from voxdet_jax.train.step import jit_loss_and_grads
    T0 = time.time()
    def log(msg):
        print(f"[{time.time() - T0:6.1f} s] {msg}", file=sys.stderr, flush=True)
    assert jax.device_count() == 4
    cfg = apply_overrides(get_experiment("tiny_synthetic"), OVERRIDES)
    batch = make_batch()

    def leaves(tree, dtype=None):
        return [np.asarray(x, dtype) for x in jax.tree.leaves(tree)]

    def rel_err(ref, got):
        # leaf by leaf, relative to each leaf's scale
        return max(float(np.max(np.abs(a - b)) / (np.max(np.abs(a)) + 1e-12))
                   for a, b in zip(ref, got) if np.max(np.abs(a)) > 1e-6)

    def abs_err(ref, got):
        return max(float(np.max(np.abs(a - b))) for a, b in zip(ref, got))

    runs = {
        "one": build_run(cfg, devices=jax.devices()[:1]),
        "four": build_run(cfg),                                        # mesh data=4
        "spatial": build_run(apply_overrides(cfg, ["train.mesh_spatial=2"])),   # mesh data=2 x spatial=2
    }
    assert dict(runs["one"].mesh.shape) == {"data": 1, "spatial": 1}
    assert dict(runs["four"].mesh.shape) == {"data": 4, "spatial": 1}
    assert dict(runs["spatial"].mesh.shape) == {"data": 2, "spatial": 2}
    out = {}
    for name, run in runs.items():
        dev = put_batch(batch, run.mesh)
        if name != "one":
            assert len(dev["points"].sharding.device_set) == 4 and len(dev["labels"].sharding.device_set) == 4
        (loss, _), grads, bs, _ = jit_loss_and_grads(run.defs, run.step_cfg, run.mesh, run.state)(run.state, dev)
        out[name] = {"loss": float(loss), "grads": leaves(grads), "bs": leaves(bs, np.float64)}
        log(f"{name}: loss and grads")
        if name in ("one", "four"):
            # the train step's update, applied to these gradients (what train_step does after loss_and_grads)
            # jitted: op-by-op dispatch of the optimiser over the ~200 leaves took longer than compiling it
            update = jax.jit(lambda g, s, p: optax.apply_updates(p, run.tx.update(g, s, p)[0]))
            out[name]["params"] = leaves(update(grads, run.state.opt_state, run.state.params))
            log(f"{name}: update")
        if name in ("one", "spatial"):
            cm, pred = run.eval_step(run.state, dev)
            out[name]["cm"], out[name]["pred"] = np.asarray(cm).astype(np.int64), np.asarray(pred)
            log(f"{name}: eval")
    one, four, sp = out["one"], out["four"], out["spatial"]
    print(json.dumps({
        "data_parallel": {
            "loss": [one["loss"], four["loss"]], "g_err": rel_err(one["grads"], four["grads"]),
            "bs_err": abs_err(one["bs"], four["bs"]), "p_err": abs_err(one["params"], four["params"]),
            "lr0": cfg.train.max_lr / 25,
        },
        "spatial": {
            "pred_equal_frac": float(np.mean(sp["pred"] == one["pred"])), "n_voxels": int(one["pred"].size),
            "cm_diff": int(np.abs(sp["cm"] - one["cm"]).sum()),
            "loss": [sp["loss"], one["loss"]], "g_err": rel_err(one["grads"], sp["grads"]),
        },
    }))
    """


@pytest.fixture(scope="module")
def four_devices():
    # the two scenarios had 900 s each as separate subprocesses; together they keep that budget (a hang guard: the
    # subprocess took 854 s at a load average of ~15 on the 2 cores)
    return run(SCRIPT, FOUR_DEVICES, timeout=1800)


def test_data_parallel_step_equals_single_device(four_devices):
    res = four_devices["data_parallel"]
    np.testing.assert_allclose(res["loss"][1], res["loss"][0], rtol=1e-6)
    assert res["g_err"] < 1e-4, res  # float reassociation across the 4 shards only
    assert res["bs_err"] < 1e-5, res  # BatchNorm statistics are global (SyncBN)
    # One AdamW step moves each parameter by ~lr * sign(g): a leaf whose gradient is ~0 (e.g. the structurally
    # zero key_norm.bias gradients) can flip sign in float noise and differ by up to 2 lr.
    assert res["p_err"] <= 2.5 * res["lr0"], res


def test_spatial_sharding_gives_the_same_outputs(four_devices):
    res = four_devices["spatial"]
    # argmax ties can flip in float noise (at most 0.1 % of the voxels); everything else is identical. A flipped
    # voxel moves one count of the confusion matrix from one cell to another: |diff| 2 per flip.
    assert res["pred_equal_frac"] > 0.999 and res["cm_diff"] <= 2 * res["n_voxels"] * 0.001, res
    np.testing.assert_allclose(res["loss"][0], res["loss"][1], rtol=1e-5)
    assert res["g_err"] < 1e-4, res


# The camera detector: 2 train steps (loss_and_grads + the AdamW update, as train_step composes them) on 1 device
# and on a data=4 mesh, from the same state, on one batch of 4 camera samples (two cameras, so the depth net's
# BatchNorm1d over the camera vector has something to normalise). The smallest camera model (preset
# tiny_camera_smoke); 1000 steps planned, so both updates run at the schedule's start lr0 = max_lr / 25.
#
# Gradients are compared from the same state (each step's 1-device state, fed to both meshes): the whole gradient
# to 1e-4 of its norm (measured: 3e-6 and 3e-7), and every leaf whose gradient is >= 1e-3 of the largest leaf's to
# 1e-3 of its own scale (measured: <= 2.5e-4, at the image backbone's BatchNorm scales and shortcut convs: a
# BatchNorm scale's gradient is sum(g * x_hat) over a zero-mean x_hat, a difference of nearly equal sums, so float
# reassociation across the 4 shards shows in its last digits). The smaller leaves (the mono depth branch behind
# train-mode BatchNorms, gradients ~5e-6 against ~1) differ by reassociation alone by up to a few % of their own
# scale. The losses and parameters are also compared along each mesh's own 2-step trajectory.
CAMERA_SCRIPT = """
    import optax
    from voxdet_jax.data.camera import camera_inputs
    from voxdet_jax.data.synthetic_camera import camera_calib
    from voxdet_jax.train.state import TrainState
    from voxdet_jax.train.step import CAMERA_BATCH_KEYS, jit_loss_and_grads, state_shardings
    assert jax.device_count() == 4
    cfg = apply_overrides(get_experiment("tiny_camera_smoke"),
                          ["data.batch_size=4", "data.label_downsample=1", "train.steps=1000"])
    rng = np.random.default_rng(0)
    samples = []
    for i, (w, h) in enumerate([(1241, 376), (1226, 370)] * 2):
        calib = camera_calib((w, h))
        image = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
        depth = np.repeat(np.repeat(rng.uniform(2.0, 14.0, (h // 8 + 1, w // 8 + 1)), 8, 0), 8, 1)[:h, :w]
        samples.append(camera_inputs(image, depth.astype(np.float32), calib["P2"], calib["Tr"], (64, 96), train=False))
    batch = {k: np.stack([s[k] for s in samples]) for k in samples[0]}
    labels = rng.integers(0, 20, (4, 16, 16, 8)).astype(np.uint8)
    labels[:, :, :, :2] = 9
    labels[:, 3:6, 6:9, 2:4] = 1
    labels[:, 12:, 12:, 5:] = 255
    batch["labels"] = labels
    assert set(CAMERA_BATCH_KEYS) <= set(batch)

    def leaves(tree):
        return [np.asarray(x) for x in jax.tree.leaves(tree)]

    def rel_err(ref, got):
        top = max(float(np.max(np.abs(a))) for a in ref)
        return max(float(np.max(np.abs(a - b)) / np.max(np.abs(a)))
                   for a, b in zip(ref, got) if np.max(np.abs(a)) >= 1e-3 * top)

    out = {}
    for name, devices in (("one", jax.devices()[:1]), ("four", None)):
        run = build_run(cfg, devices=devices)
        dev = put_batch(batch, run.mesh)
        if name == "four":
            assert len(dev["img"].sharding.device_set) == 4 and len(dev["rots"].sharding.device_set) == 4
        grads_fn = jit_loss_and_grads(run.defs, run.step_cfg, run.mesh, run.state, CAMERA_BATCH_KEYS)
        update = jax.jit(lambda g, s, p: (lambda u: (optax.apply_updates(p, u[0]), u[1]))(run.tx.update(g, s, p)))
        state, losses, grads = run.state, [], []
        for step in range(2):
            if name == "four":  # the gradient of the 1-device state of this step, on this mesh
                ref_state = jax.device_put(out["one"]["states"][step], state_shardings(run.state, run.mesh))
                grads.append(leaves(grads_fn(ref_state, dev)[1]))
            else:
                out.setdefault("one", {"states": []})["states"].append(jax.device_get(state))
            (loss, _), g, bs, other = grads_fn(state, dev)
            params, opt_state = update(g, state.opt_state, state.params)
            state = TrainState(step=state.step + 1, params=params, opt_state=opt_state, batch_stats=bs, other=other)
            losses.append(float(loss))
            if name == "one":
                grads.append(leaves(g))
        out[name] = {**out.get(name, {}), "losses": losses, "grads": grads, "params": leaves(state.params)}
    def norm_err(ref, got):
        num = sum(float(np.sum((a.astype(np.float64) - b) ** 2)) for a, b in zip(ref, got))
        return (num / sum(float(np.sum(a.astype(np.float64) ** 2)) for a in ref)) ** 0.5

    one, four = out["one"], out["four"]
    print(json.dumps({
        "losses": [one["losses"], four["losses"]],
        "g_err": [rel_err(a, b) for a, b in zip(one["grads"], four["grads"])],
        "g_norm_err": [norm_err(a, b) for a, b in zip(one["grads"], four["grads"])],
        "p_err": max(float(np.max(np.abs(a - b))) for a, b in zip(one["params"], four["params"])),
        "lr0": cfg.train.max_lr / 25,
    }))
    """


def test_camera_train_steps_on_four_devices_equal_one_device():
    res = run(CAMERA_SCRIPT, FOUR_DEVICES, timeout=1800)
    np.testing.assert_allclose(res["losses"][1], res["losses"][0], rtol=1e-6)
    assert max(res["g_norm_err"]) < 1e-4, res  # all leaves together, from the same state
    assert max(res["g_err"]) < 1e-3, res  # leaf by leaf (those >= 1e-3 of the largest), from the same state
    assert res["p_err"] <= 4.5 * res["lr0"], res  # 2 AdamW steps of <= ~2 lr0 each where a gradient is ~0

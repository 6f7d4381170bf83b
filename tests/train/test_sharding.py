"""Data-parallel and spatially sharded steps on 4 fake CPU devices, and two jax.distributed processes.

Each scenario runs in a fresh subprocess (XLA_FLAGS must be set before JAX starts).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]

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


def _run(script: str, env_extra: dict, timeout: int = 900) -> dict:
    env = dict(os.environ)
    env.update(env_extra)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run(
        [sys.executable, "-c", COMMON + textwrap.dedent(script)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=REPO,
    )
    if out.returncode != 0:
        raise AssertionError(f"subprocess failed ({out.returncode}):\n{out.stdout[-3000:]}\n{out.stderr[-6000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


FOUR_DEVICES = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}


def test_data_parallel_step_equals_single_device():
    res = _run(
        """
        import optax
        from voxdet_jax.train.step import jit_loss_and_grads
        assert jax.device_count() == 4
        cfg = apply_overrides(get_experiment("tiny_synthetic"), OVERRIDES)
        batch = make_batch()
        out = {}
        for name, devices in (("one", jax.devices()[:1]), ("four", jax.devices())):
            run = build_run(cfg, devices=devices)
            assert run.mesh.shape["data"] == len(devices)
            dev = put_batch(batch, run.mesh)
            if name == "four":
                assert len(dev["points"].sharding.device_set) == 4
            (loss, _), grads, bs, _ = jit_loss_and_grads(run.defs, run.step_cfg, run.mesh, run.state)(run.state, dev)
            # the train step's update, applied to these gradients (what train_step does after loss_and_grads)
            updates, _ = run.tx.update(grads, run.state.opt_state, run.state.params)
            params = optax.apply_updates(run.state.params, updates)
            out[name] = {
                "loss": float(loss),
                "grads": [np.asarray(g) for g in jax.tree.leaves(grads)],
                "bs": [np.asarray(b, np.float64) for b in jax.tree.leaves(bs)],
                "params": [np.asarray(p) for p in jax.tree.leaves(params)],
            }
        # gradients leaf by leaf, relative to each leaf's scale
        g_err = max(float(np.max(np.abs(a - b)) / (np.max(np.abs(a)) + 1e-12))
                    for a, b in zip(out["one"]["grads"], out["four"]["grads"]) if np.max(np.abs(a)) > 1e-6)
        bs_err = max(float(np.max(np.abs(a - b))) for a, b in zip(out["one"]["bs"], out["four"]["bs"]))
        p_err = max(float(np.max(np.abs(a - b))) for a, b in zip(out["one"]["params"], out["four"]["params"]))
        print(json.dumps({"loss": [out["one"]["loss"], out["four"]["loss"]], "g_err": g_err, "bs_err": bs_err,
                          "p_err": p_err, "lr0": cfg.train.max_lr / 25}))
        """,
        FOUR_DEVICES,
    )
    np.testing.assert_allclose(res["loss"][1], res["loss"][0], rtol=1e-6)
    assert res["g_err"] < 1e-4, res  # float reassociation across the 4 shards only
    assert res["bs_err"] < 1e-5, res  # BatchNorm statistics are global (SyncBN)
    # One AdamW step moves each parameter by ~lr * sign(g): a leaf whose gradient is ~0 (e.g. the structurally
    # zero key_norm.bias gradients) can flip sign in float noise and differ by up to 2 lr.
    assert res["p_err"] <= 2.5 * res["lr0"], res


def test_spatial_sharding_gives_the_same_outputs():
    res = _run(
        """
        cfg = apply_overrides(get_experiment("tiny_synthetic"), OVERRIDES + ["train.mesh_spatial=2", "data.batch_size=2"])
        batch = make_batch(b=2)
        sharded = build_run(cfg)                               # mesh data=2 x spatial=2
        assert dict(sharded.mesh.shape) == {"data": 2, "spatial": 2}
        from voxdet_jax.configs import apply_overrides as ao
        single = build_run(ao(cfg, ["train.mesh_spatial=1"]), devices=jax.devices()[:1])
        dev_s = put_batch(batch, sharded.mesh)
        assert len(dev_s["labels"].sharding.device_set) == 4
        cm_s, pred_s = sharded.eval_step(sharded.state, dev_s)
        cm_1, pred_1 = single.eval_step(single.state, put_batch(batch, single.mesh))
        from voxdet_jax.train.step import jit_loss_and_grads
        (l_s, _), g_s, _, _ = jit_loss_and_grads(sharded.defs, sharded.step_cfg, sharded.mesh, sharded.state)(
            sharded.state, dev_s)
        (l_1, _), g_1, _, _ = jit_loss_and_grads(single.defs, single.step_cfg, single.mesh, single.state)(
            single.state, put_batch(batch, single.mesh))
        g_err = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / (np.max(np.abs(np.asarray(a))) + 1e-12))
                    for a, b in zip(jax.tree.leaves(g_1), jax.tree.leaves(g_s)) if np.max(np.abs(np.asarray(a))) > 1e-6)
        print(json.dumps({
            "pred_equal_frac": float(np.mean(np.asarray(pred_s) == np.asarray(pred_1))),
            "cm_diff": int(np.abs(np.asarray(cm_s).astype(int) - np.asarray(cm_1)).sum()),
            "loss": [float(l_s), float(l_1)],
            "g_err": g_err,
        }))
        """,
        FOUR_DEVICES,
    )
    # argmax ties can flip in float noise; everything else is identical
    assert res["pred_equal_frac"] > 0.999 and res["cm_diff"] <= 2 * 32 * 32 * 16 * 2 * 0.001, res
    np.testing.assert_allclose(res["loss"][0], res["loss"][1], rtol=1e-5)
    assert res["g_err"] < 1e-4, res


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_with_jax_distributed_agree_with_one():
    script = """
        import os
        pid = int(os.environ["PID"])
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(coordinator_address=os.environ["COORD"], num_processes=2, process_id=pid)
        assert jax.process_count() == 2 and jax.device_count() == 2
        cfg = apply_overrides(get_experiment("tiny_synthetic"), OVERRIDES + ["data.batch_size=2"])
        run = build_run(cfg)
        losses, gnorms = [], []
        state = run.state
        for s in range(3):
            state, m = run.train_step(state, put_batch(make_batch(b=2, seed=s), run.mesh))
            losses.append(float(m["loss"]))
            gnorms.append(float(m["grad_norm"]))
        print(json.dumps({"losses": losses, "gnorm": gnorms}))
        """
    single = _run(
        """
        cfg = apply_overrides(get_experiment("tiny_synthetic"), OVERRIDES + ["data.batch_size=2"])
        run = build_run(cfg, devices=jax.devices()[:1])
        losses, gnorms, state = [], [], run.state
        for s in range(3):
            state, m = run.train_step(state, put_batch(make_batch(b=2, seed=s), run.mesh))
            losses.append(float(m["loss"]))
            gnorms.append(float(m["grad_norm"]))
        print(json.dumps({"losses": losses, "gnorm": gnorms}))
        """,
        {"JAX_PLATFORMS": "cpu"},
    )
    coord = f"127.0.0.1:{_free_port()}"
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["JAX_PLATFORMS"] = "cpu"
    env["COORD"] = coord
    procs = []
    for pid in range(2):
        e = dict(env, PID=str(pid))
        procs.append(
            subprocess.Popen(
                [sys.executable, "-c", COMMON + textwrap.dedent(script)],
                env=e,
                cwd=REPO,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
        )
    results = []
    for p in procs:
        try:
            out, err = p.communicate(timeout=900)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            pytest.fail("jax.distributed processes timed out")
        if p.returncode != 0:
            raise AssertionError(f"process failed:\n{err[-6000:]}")
        results.append(json.loads(out.strip().splitlines()[-1]))
    for r in results:
        # step 1 is exact up to float reassociation; later steps inherit Adam's sign-flip noise (see above)
        np.testing.assert_allclose(r["losses"][0], single["losses"][0], rtol=1e-6)
        np.testing.assert_allclose(r["gnorm"][0], single["gnorm"][0], rtol=1e-5)
        np.testing.assert_allclose(r["losses"], single["losses"], rtol=1e-4)

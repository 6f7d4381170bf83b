"""Two jax.distributed processes (one CPU device each, gloo collectives) train exactly as one process.

The single-process reference runs at the same time as the two processes (three fresh interpreters, started
together). The two processes cannot share one compiled executable: ``jax_share_binary_between_hosts`` deadlocks on
CPU, because the persistent-cache key of a multi-process program hashes each process's own view of the device
topology (``accelerator_config``), so process 1 waits for a key that process 0 never publishes.
"""

from __future__ import annotations

import numpy as np
from multidevice import finish, free_port, start

STEPS = """
    def three_steps(run):
        losses, gnorms, state = [], [], run.state
        for s in range(3):
            state, m = run.train_step(state, put_batch(make_batch(b=2, seed=s), run.mesh))
            losses.append(float(m["loss"]))
            gnorms.append(float(m["grad_norm"]))
        return {"losses": losses, "gnorm": gnorms}

    # The smallest network (ablation row (a): no regression branch, no aggregation, plain FPN; BatchNorm, the
    # LiDAR encoder and the classification losses kept): what is tested here is the process boundary -- batch
    # assembled from per-process shards, SyncBN statistics and gradients all-reduced over gloo, replicated state
    # -- which the full model adds nothing to (test_sharding.py checks it on the data axis of one process).
    ROW_A = ["model.use_reg_branch=False", "model.use_cls_aggregation=False", "model.sve=none"]
    cfg = apply_overrides(get_experiment("tiny_synthetic"), OVERRIDES + ROW_A + ["data.batch_size=2"])
    """

DISTRIBUTED = """
    import os
    pid = int(os.environ["PID"])
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=os.environ["COORD"], num_processes=2, process_id=pid)
    assert jax.process_count() == 2 and jax.device_count() == 2
    run = build_run(cfg)
    assert dict(run.mesh.shape) == {"data": 2, "spatial": 1}
    print(json.dumps(three_steps(run)))
    """

SINGLE = """
    run = build_run(cfg, devices=jax.devices()[:1])
    print(json.dumps(three_steps(run)))
    """


def test_two_processes_with_jax_distributed_agree_with_one():
    cpu = {"JAX_PLATFORMS": "cpu"}
    coord = f"127.0.0.1:{free_port()}"
    procs = [start(STEPS + SINGLE, cpu)]
    procs += [start(STEPS + DISTRIBUTED, dict(cpu, COORD=coord, PID=str(pid))) for pid in range(2)]
    single, *results = finish(procs)
    assert len(results) == 2
    for r in results:
        # step 1 is exact up to float reassociation; later steps inherit Adam's sign-flip noise (test_sharding.py)
        np.testing.assert_allclose(r["losses"][0], single["losses"][0], rtol=1e-6)
        np.testing.assert_allclose(r["gnorm"][0], single["gnorm"][0], rtol=1e-5)
        np.testing.assert_allclose(r["losses"], single["losses"], rtol=1e-4)

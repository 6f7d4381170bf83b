"""The jitted train step lowers to the same program in every process, whatever its ``PYTHONHASHSEED``.

The persistent XLA compilation cache (``JAX_COMPILATION_CACHE_DIR``) keys an executable by the hash of the lowered
module: a step whose HLO depended on Python's per-process string hashing (iterating a set of names while building
the state, the optimiser or the step) would never hit the cache from another process, and every run, resumed
run, evaluation and test would compile it again.
"""

from __future__ import annotations

import difflib

from multidevice import finish, start

LOWER = """
    import hashlib, os
    from pathlib import Path
    # the small model with every optional part on: aux head, DropPath (RNG state), aggregation
    cfg = apply_overrides(get_experiment("tiny_synthetic"),
                          OVERRIDES + ["data.batch_size=1", "model.aux_head=true", "model.drop_path_rate=0.1"])
    run = build_run(cfg, devices=jax.devices()[:1])
    host = make_batch(b=1)
    batch = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in host.items()}
    # (the eval step's forward is contained in the train step's: lowering it as well would only add time)
    text = run.train_step.lower(run.state, batch).as_text()
    Path(os.environ["OUT"], "train_step.mlir").write_text(text)
    print(json.dumps({"train_step": hashlib.sha256(text.encode()).hexdigest()}))
    """


def test_lowered_train_step_does_not_depend_on_the_hash_seed(tmp_path):
    dirs = [tmp_path / f"seed{seed}" for seed in (1, 2)]
    procs = []
    for seed, d in zip((1, 2), dirs):
        d.mkdir()
        procs.append(start(LOWER, {"JAX_PLATFORMS": "cpu", "PYTHONHASHSEED": str(seed), "OUT": str(d)}))
    a, b = finish(procs)
    assert set(a) == {"train_step"}
    for name in a:
        if a[name] != b[name]:
            ta, tb = ((d / f"{name}.mlir").read_text().splitlines() for d in dirs)
            diff = "\n".join(
                list(difflib.unified_diff(ta, tb, "PYTHONHASHSEED=1", "PYTHONHASHSEED=2", lineterm=""))[:60]
            )
            raise AssertionError(f"{name}: the lowered module differs between the two processes:\n{diff}")

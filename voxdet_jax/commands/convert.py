"""``voxdet-jax convert``: official torch VoxDet-L checkpoints <-> voxdet-jax work directories.

* ``voxdet-jax convert --from-torch CKPT --preset P --out DIR``: read a Lightning ``.ckpt``/``.pt`` (torch needed),
  ``.safetensors`` or ``.npz`` state dict, check every key and shape against the preset's model (all problems
  reported at once), and write ``DIR`` atomically as a work directory (orbax checkpoint + ``config.json`` +
  ``porting.json``) that ``voxdet-jax evaluate/predict/parity`` read. ``--official-config FILE`` instead of
  ``--preset`` builds the config from an official mmdet ``model`` dict (``.json``) or a fixture's ``meta_json``
  (``.npz``); ``--set model.KEY=VALUE`` overrides fields (``KEY=VALUE`` means ``model.KEY``).
* ``voxdet-jax convert --to-torch DIR --out FILE``: the official state dict of a work directory's checkpoint:
  ``FILE.ckpt``/``.pt`` via ``torch.save({"state_dict": {"model." + key: tensor}})`` (what the official code
  loads), or ``.safetensors``/``.npz`` without torch.
"""

from __future__ import annotations

import argparse

NAME = "convert"
HELP = "convert official torch VoxDet-L checkpoints to voxdet-jax work directories and back"


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--from-torch", metavar="CKPT", help="official state dict: .ckpt/.pt (torch), .safetensors, .npz")
    src.add_argument("--to-torch", metavar="DIR", help="a voxdet-jax work directory (converted or trained)")
    cfg = p.add_mutually_exclusive_group()
    cfg.add_argument("--preset", help="model preset of the checkpoint (with --from-torch), e.g. voxdet_l_semantickitti")
    cfg.add_argument("--official-config", metavar="FILE",
                     help="official model config: a .json model dict / fixture meta, or a fixture .npz (meta_json)")  # fmt: skip
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field (model.KEY or train.KEY; bare KEY = model.KEY); repeatable")  # fmt: skip
    p.add_argument("--out", required=True, help="--from-torch: output work directory; --to-torch: output file")
    p.add_argument("--which", choices=("latest", "best"), default="latest", help="--to-torch: which checkpoint")
    p.add_argument("--overwrite", action="store_true", help="replace an existing non-empty output directory")


def _official_model_cfg(path: str):
    import json
    from pathlib import Path

    import numpy as np

    f = Path(path)
    if not f.is_file():
        raise FileNotFoundError(f"--official-config {path!r} not found")
    if f.suffix == ".npz":
        try:
            with np.load(f, allow_pickle=False) as z:
                if "meta_json" not in z.files:
                    raise ValueError(f"--official-config {path!r}: the .npz has no meta_json entry")
                return json.loads(str(z["meta_json"]))
        except (OSError, EOFError) as err:
            raise ValueError(f"--official-config {path!r}: unreadable .npz: {err}") from None
    try:
        return json.loads(f.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"--official-config {path!r}: not valid JSON: {err}") from None


def run(args: argparse.Namespace) -> int:
    import json

    if args.to_torch is not None:
        if args.preset or args.official_config or args.set:
            raise ValueError(
                "--to-torch takes the config from the work directory; drop --preset/--official-config/--set"
            )
        from voxdet_jax.porting.checkpoints import write_state_dict
        from voxdet_jax.porting.convert import load_workdir_model, to_torch

        model, exp, meta = load_workdir_model(args.to_torch, which=args.which)
        sd = to_torch(model, prefix="")
        path = write_state_dict(sd, args.out)
        print(json.dumps({"out": str(path), "keys": len(sd), "step": int(meta.get("step", -1)), "config": exp.name}))
        return 0

    from voxdet_jax.configs import apply_overrides
    from voxdet_jax.porting.convert import config_from_official, converted_experiment, from_torch, save_converted

    if args.official_config:
        exp = converted_experiment(config_from_official(_official_model_cfg(args.official_config)), None)
        preset_name = None
    elif args.preset:
        from voxdet_jax.configs import get_model_config

        exp = converted_experiment(get_model_config(args.preset), args.preset)
        preset_name = args.preset
    else:
        raise ValueError("--from-torch needs --preset NAME or --official-config FILE")
    sets = [s if "." in s.split("=", 1)[0] else f"model.{s}" for s in args.set]
    exp = apply_overrides(exp, sets)
    model = from_torch(args.from_torch, exp.model)
    out = save_converted(
        model, args.out, preset_name=preset_name, experiment=exp, source=str(args.from_torch), overwrite=args.overwrite
    )
    from voxdet_jax.nn.layers import count_params

    print(json.dumps({"out": str(out), "config": exp.name, "params": int(count_params(model))}))
    return 0

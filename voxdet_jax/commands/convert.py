"""``voxdet-jax convert``: official torch VoxDet checkpoints (VoxDet-L and camera) <-> voxdet-jax work directories.

* ``voxdet-jax convert --from-torch CKPT --preset P --out DIR``: read a Lightning ``.ckpt``/``.pt`` (torch needed),
  ``.safetensors`` or ``.npz`` state dict (or an official reference fixture ``.npz``: its ``sd/*`` entries), check every key and shape against the preset's model (all problems
  reported at once), and write ``DIR`` atomically as a work directory (orbax checkpoint + ``config.json`` +
  ``porting.json``) that ``voxdet-jax evaluate/predict/parity`` read. ``--official-config FILE`` instead of
  ``--preset`` builds the config from an official mmdet ``model`` dict (``.json``) or a fixture's ``meta_json``
  (``.npz``); ``--set model.KEY=VALUE`` overrides fields (``KEY=VALUE`` means ``model.KEY``). Neither is needed for
  a file ``convert --to-torch`` wrote (it carries its config) nor for a reference fixture (its ``meta_json``).
* ``voxdet-jax convert --to-torch DIR --out FILE``: the official state dict of a work directory's checkpoint:
  ``FILE.ckpt``/``.pt`` via ``torch.save({"state_dict": {"model." + key: tensor}})`` (what the official code
  loads), or ``.safetensors``/``.npz`` without torch; the run's config goes with it
  (:func:`voxdet_jax.porting.checkpoints.write_state_dict`).

Arguments, configs and paths are checked before JAX is imported.
"""

from __future__ import annotations

import argparse

from voxdet_jax.choices import CHECKPOINT_WHICH

NAME = "convert"
HELP = "convert official torch VoxDet checkpoints (LiDAR or camera) to voxdet-jax work directories and back"


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--from-torch", metavar="CKPT", help="official state dict: .ckpt/.pt (torch), .safetensors, .npz")
    src.add_argument("--to-torch", metavar="DIR", help="a voxdet-jax work directory (converted or trained)")
    cfg = p.add_mutually_exclusive_group()
    cfg.add_argument("--preset", help="model preset of the checkpoint (with --from-torch), e.g. voxdet_l_semantickitti "
                     "or voxdet_c_semantickitti")  # fmt: skip
    cfg.add_argument("--official-config", metavar="FILE",
                     help="official model config: a .json model dict / fixture meta, or a fixture .npz (meta_json)")  # fmt: skip
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field (model.KEY or train.KEY; bare KEY = model.KEY); repeatable")  # fmt: skip
    p.add_argument("--out", required=True, help="--from-torch: output work directory; --to-torch: output file")
    p.add_argument("--which", choices=CHECKPOINT_WHICH, default="latest", help="--to-torch: which checkpoint")
    p.add_argument("--overwrite", action="store_true", help="replace an existing non-empty output directory")


def _official_model_cfg(path: str):
    import json
    from pathlib import Path

    f = Path(path)
    if not f.is_file():
        raise FileNotFoundError(f"--official-config {path!r} not found")
    if f.suffix == ".npz":
        from voxdet_jax.data.npfile import load_npz

        meta = load_npz(f, "--official-config", keys=["meta_json"])["meta_json"]
        if meta.dtype.kind not in "SU" or meta.ndim != 0:
            raise ValueError(f"--official-config {path!r}: meta_json is a {meta.dtype} {meta.shape} array, not a "
                             "JSON string")  # fmt: skip
        try:
            return json.loads(str(meta))
        except json.JSONDecodeError as err:
            raise ValueError(f"--official-config {path!r}: meta_json is not valid JSON: {err}") from None
    try:
        return json.loads(f.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"--official-config {path!r}: not valid JSON: {err}") from None


def _check_out_file(path: str) -> None:
    from pathlib import Path

    from voxdet_jax.commands._validate import check_output_dir
    from voxdet_jax.porting.checkpoints import SUFFIXES

    p = Path(path)
    if p.suffix.lower() not in SUFFIXES:
        raise ValueError(f"--out {path!r}: unknown format {p.suffix!r}; expected one of {', '.join(SUFFIXES)}")
    if p.is_dir():
        raise IsADirectoryError(f"--out {path!r}: expected a file name, got a directory")
    check_output_dir(str(p.parent), "--out")


def _source_experiment(args: argparse.Namespace):
    """``(ExperimentConfig, preset name or None)`` for ``--from-torch``, JAX-free."""
    import json

    from voxdet_jax.configs import ExperimentConfig, get_model_config
    from voxdet_jax.porting.checkpoints import read_export_config
    from voxdet_jax.porting.official_config import converted_experiment

    if args.official_config:
        model_cfg = _official_model_cfg(args.official_config)
        return converted_experiment(_official(model_cfg, args.from_torch), None), None
    if args.preset:
        try:
            return converted_experiment(get_model_config(args.preset), args.preset), args.preset
        except ValueError as err:
            raise ValueError(f"--preset: {err}") from None
    own = read_export_config(args.from_torch)
    if own is not None:
        try:
            exp = ExperimentConfig.from_dict(own)
        except ValueError as err:
            raise ValueError(f"--from-torch {args.from_torch!r}: its voxdet-jax config is unreadable: {err}") from None
        return exp, None
    if args.from_torch.endswith(".npz"):
        import numpy as np

        try:
            with np.load(args.from_torch, allow_pickle=False) as z:
                meta = str(z["meta_json"]) if "meta_json" in z.files else None
        except Exception:  # noqa: BLE001 - read_state_dict reports an unreadable file with its reason
            meta = None
        if meta is not None and "model_cfg" in meta:
            return converted_experiment(_official(json.loads(meta), args.from_torch), None), None
    raise ValueError(
        "--from-torch needs --preset NAME or --official-config FILE: the file carries no voxdet-jax config "
        "(only `convert --to-torch` exports and reference fixtures do)"
    )


def _official(model_cfg: dict, ckpt: str):
    """``config_from_official`` of a model dict; a camera one reads what its dict does not state (the backbone's
    stem width) from the checkpoint ``ckpt``."""
    from voxdet_jax.porting.official_config import config_from_official

    cfg = model_cfg.get("model_cfg", model_cfg) if isinstance(model_cfg, dict) else model_cfg
    state_dict = None
    if isinstance(cfg, dict) and cfg.get("type") == "VoxDet":
        from voxdet_jax.porting.checkpoints import read_state_dict

        try:
            state_dict = read_state_dict(ckpt)
        except (ValueError, FileNotFoundError):
            state_dict = None  # from_torch reports an unreadable checkpoint with its reason
    return config_from_official(model_cfg, state_dict=state_dict)


def _key_hint(path: str, model_cfg) -> str:
    """A hint for a state dict that does not fit: the presets whose head it matches, and whether the auxiliary
    OccHead is present in one and not the other."""
    from voxdet_jax.configs import get_model_config, preset_names
    from voxdet_jax.porting.checkpoints import read_state_dict

    try:
        sd = read_state_dict(path)
    except (ValueError, FileNotFoundError):
        return ""
    parts = []
    w = sd.get("pts_bbox_head.cls_convs.0.3.weight")  # the classifier: (num_classes, head_channels, 1, 1, 1)
    if w is not None and w.ndim == 5:
        classes, width = int(w.shape[0]), int(w.shape[1])
        models = {n: get_model_config(n) for n in preset_names()}
        heads = {n: (m.num_classes, m.head_channels) for n, m in models.items() if hasattr(m, "head_channels")}
        like = [n for n, head in heads.items() if head == (classes, width)]
        where = f"like preset {', '.join(like)}" if like else "like no preset: --official-config FILE or --set"
        parts.append(f"its head has {classes} classes x {width} channels (model.head_channels={width}), {where}")
    has_aux = any(k.startswith("pts_bbox_head_aux.") for k in sd)
    if has_aux and not model_cfg.aux_head:
        parts.append("it has the auxiliary OccHead (pts_bbox_head_aux.*): add --set aux_head=true")
    if not has_aux and model_cfg.aux_head:
        parts.append("it has no auxiliary OccHead keys (pts_bbox_head_aux.*): add --set aux_head=false")
    if not parts:
        parts.append("the keys or shapes belong to another configuration: give the one it was trained with")
    return "hint: " + "; ".join(parts) + " (`voxdet-jax train --help` lists presets and --set keys)"


def run(args: argparse.Namespace) -> int:
    import json

    from voxdet_jax.commands._validate import check_input_file, check_output_dir

    if args.to_torch is not None:
        if args.preset or args.official_config or args.set:
            raise ValueError(
                "--to-torch takes the config from the work directory; drop --preset/--official-config/--set"
            )
        from voxdet_jax.train.workdir import validate_workdir

        validate_workdir(args.to_torch, args.which, arg="--to-torch")
        _check_out_file(args.out)
        from voxdet_jax.porting.checkpoints import write_state_dict
        from voxdet_jax.porting.convert import load_workdir_model, to_torch

        model, exp, meta = load_workdir_model(args.to_torch, which=args.which)
        sd = to_torch(model, prefix="")
        path = write_state_dict(sd, args.out, config_json=exp.to_json())
        print(json.dumps({"out": str(path), "keys": len(sd), "step": int(meta.get("step", -1)), "config": exp.name}))
        return 0

    from pathlib import Path

    from voxdet_jax.configs import apply_overrides
    from voxdet_jax.porting.checkpoints import SUFFIXES

    src = check_input_file(args.from_torch, "--from-torch")
    if src.suffix.lower() not in SUFFIXES:
        raise ValueError(f"--from-torch {args.from_torch!r}: unknown format {src.suffix!r}; expected one of "
                         f"{', '.join(SUFFIXES)}")  # fmt: skip
    out = check_output_dir(args.out, "--out")
    if out.is_dir() and any(out.iterdir()) and not args.overwrite:
        raise FileExistsError(f"--out {args.out!r}: already exists and is not empty (--overwrite replaces it)")
    exp, preset_name = _source_experiment(args)
    sets = [s if "." in s.split("=", 1)[0] else f"model.{s}" for s in args.set]
    exp = apply_overrides(exp, sets)
    from voxdet_jax.porting.convert import from_torch, save_converted

    try:
        model = from_torch(args.from_torch, exp.model)
    except ValueError as err:
        hint = _key_hint(args.from_torch, exp.model) if "does not fit" in str(err) else ""
        raise ValueError(f"{err}\n{hint}" if hint else str(err)) from None
    written = save_converted(model, Path(args.out), preset_name=preset_name, experiment=exp,
                             source=str(args.from_torch), overwrite=args.overwrite)  # fmt: skip
    from voxdet_jax.nn.layers import count_params

    print(json.dumps({"out": str(written), "config": exp.name, "params": int(count_params(model))}))
    return 0

"""voxdet_lidar_e2e.npz: the converted official model reproduces the torch outputs, through the API and the CLI.

Tolerances: fixtures README (float32 CPU torch vs XLA, conv/GN chains): rtol 1e-4 / atol 1e-5; pred exact.
"""

import json

import numpy as np
import pytest
from conftest import fixtures_dir, torch_or_skip

from voxdet_jax import cli
from voxdet_jax.porting import parity
from voxdet_jax.porting.checkpoints import write_state_dict
from voxdet_jax.porting.convert import config_from_official, from_torch, load_workdir_model
from voxdet_jax.porting.torch_state import state_dict_from_fixture

FIXTURE = "voxdet_lidar_e2e"


@pytest.fixture(scope="module")
def e2e():
    from conftest import load_fixture

    return load_fixture(FIXTURE)


@pytest.fixture(scope="module")
def e2e_model(e2e):
    return from_torch(state_dict_from_fixture(e2e), config_from_official(e2e["meta"]))


def test_api_parity(e2e, e2e_model):
    model = e2e_model
    rows = {r.name: r for r in parity.run_parity(model, e2e)}
    assert set(rows) == {"out/eval/output_voxels", "out/eval/output_bbox", "out/eval/pred"}
    for r in rows.values():
        assert r.ok, parity.format_rows(list(rows.values()))
    assert rows["out/eval/output_voxels"].max_abs < 1e-5 and rows["out/eval/output_bbox"].max_abs < 1e-5
    assert rows["out/eval/pred"].max_abs == 0
    # a perturbed reference is caught (the verdict is not vacuous)
    bad = dict(e2e)
    bad["out/eval/output_bbox"] = e2e["out/eval/output_bbox"] + 1e-3
    row = next(r for r in parity.run_parity(model, bad) if r.name == "out/eval/output_bbox")
    assert row.ok is False and abs(row.max_abs - 1e-3) < 1e-5


def test_intermediate_rows_mechanics(e2e, e2e_model):
    """mid/* rows: the e2e fixture has no torch intermediates, so this checks only the mechanics (names, the
    channel-last -> torch layout move, skipped unknown names) with the JAX model's own intermediates."""
    mid = parity.eval_outputs(e2e_model, e2e)["mid"]
    neck = np.moveaxis(np.asarray(mid["voxel_neck:out0"]), -1, 1)  # (B, C, X, Y, Z) like a torch hook
    ref = dict(e2e)
    ref["mid/voxel_neck:out0"] = neck
    ref["mid/local_encoder_neck:cls0"] = np.moveaxis(np.asarray(mid["local_encoder_neck:cls0"]), -1, 1) + 0.5
    ref["mid/no_such_module:out"] = neck
    rows = {r.name: r for r in parity.run_parity(e2e_model, ref)}
    assert rows["mid/voxel_neck:out0"].ok and rows["mid/voxel_neck:out0"].shape == (1, 16, 8, 8, 4)
    assert rows["mid/local_encoder_neck:cls0"].ok is False
    assert rows["mid/no_such_module:out"].ok is None and "no such JAX intermediate" in parity.format_rows(
        list(rows.values())
    )


@pytest.mark.slow
def test_api_train_parity_losses(e2e, e2e_model):
    """Training forward (BN batch statistics, aux head) + official losses: each of the 7 terms, the total, pred."""
    rows = parity.run_train_parity(e2e_model, e2e)
    names = {r.name for r in rows}
    assert names == {f"out/train/{k}" for k in e2e["meta"]["losses"]} | {"out/train/loss_total", "out/train/pred"}
    assert all(r.ok for r in rows), parity.format_rows(rows)
    assert max(r.max_rel for r in rows) < 1e-5


@pytest.mark.slow
def test_cli_convert_parity_and_back(tmp_path, capsys, e2e):
    ref = fixtures_dir() / f"{FIXTURE}.npz"
    sd = state_dict_from_fixture(e2e)
    src = write_state_dict(sd, tmp_path / "official.safetensors")  # keys "model.*", no torch needed
    out = tmp_path / "converted"
    assert cli.main(["convert", "--from-torch", str(src), "--official-config", str(ref), "--out", str(out)]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["params"] == 421_076
    assert (out / "config.json").is_file() and (out / "porting.json").is_file()

    assert cli.main(["parity", "--ckpt", str(out), "--reference", str(ref), "--json", "--train"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    rows = [json.loads(x) for x in lines if x.startswith("{")]
    names = {r["name"] for r in rows}
    assert {"out/eval/output_voxels", "out/eval/output_bbox", "out/eval/pred", "out/train/loss_total"} <= names
    assert len(rows) == 12 and all(r["ok"] for r in rows) and lines[-1] == "parity: 12/12 within tolerance"

    # back to the official layout: a Lightning .ckpt when torch is there, else .npz
    try:
        torch = torch_or_skip()
        back_path = tmp_path / "back.ckpt"
    except pytest.skip.Exception:
        torch, back_path = None, tmp_path / "back.npz"
    assert cli.main(["convert", "--to-torch", str(out), "--out", str(back_path)]) == 0
    if torch is not None:
        back = torch.load(back_path, weights_only=True)["state_dict"]
        back = {k: v.numpy() for k, v in back.items()}
    else:
        back = dict(np.load(back_path))
    assert set(back) == {"model." + k for k in sd}
    for k, v in sd.items():
        assert back["model." + k].dtype == v.dtype and back["model." + k].shape == v.shape, k
        assert back["model." + k].tobytes() == v.tobytes(), k


def test_cli_bad_inputs_leave_no_directory(tmp_path, capsys, e2e):
    ref = fixtures_dir() / f"{FIXTURE}.npz"
    sd = state_dict_from_fixture(e2e)
    out = tmp_path / "converted"
    renamed = dict(sd)
    renamed["voxel_neck.fpn_convs.1.gn.bais"] = renamed.pop("voxel_neck.fpn_convs.1.gn.bias")
    cases = {
        "renamed.npz": (renamed, "missing keys (1): voxel_neck.fpn_convs.1.gn.bias"),
        "shape.npz": (
            {**sd, "pts_bbox_head.cls_convs.0.3.weight": np.zeros((19, 8, 1, 1, 1), np.float32)},
            "pts_bbox_head.cls_convs.0.3.weight: expected torch shape (20, 8, 1, 1, 1), got (19, 8, 1, 1, 1)",
        ),
    }
    for name, (bad, expected) in cases.items():
        path = write_state_dict(bad, tmp_path / name)
        assert cli.main(["convert", "--from-torch", str(path), "--official-config", str(ref), "--out", str(out)]) == 2
        assert expected in capsys.readouterr().err
    truncated = tmp_path / "truncated.npz"
    data = write_state_dict(sd, tmp_path / "full.npz").read_bytes()
    truncated.write_bytes(data[: len(data) - 1000])
    assert cli.main(["convert", "--from-torch", str(truncated), "--official-config", str(ref), "--out", str(out)]) == 2
    assert "truncated or corrupt" in capsys.readouterr().err
    assert cli.main(["convert", "--from-torch", str(truncated), "--preset", "nope", "--out", str(out)]) == 2
    assert "valid presets" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full.npz", "renamed.npz", "shape.npz", "truncated.npz"]


def test_cli_paper_fidelity_is_warned(tmp_path, capsys, e2e):
    ref = fixtures_dir() / f"{FIXTURE}.npz"
    src = write_state_dict(state_dict_from_fixture(e2e), tmp_path / "official.npz")
    out = tmp_path / "paper"
    argv = ["convert", "--from-torch", str(src), "--official-config", str(ref), "--out", str(out)]
    with pytest.warns(UserWarning, match="model.sampler='paper'"):
        assert cli.main(argv + ["--set", "sampler=paper"]) == 0
    assert "WARNING" in capsys.readouterr().out
    assert json.loads((out / "porting.json").read_text())["fidelity"] == {"sampler": "paper", "loss": "official"}
    with pytest.warns(UserWarning, match="trained with the official sampler"):
        model, exp, _ = load_workdir_model(out)
    assert exp.model.sampler == "paper" and model.config.sampler == "paper"


# ---------------------------------------------------------------------------------------------------------------
# the camera model: voxdet_camera_e2e.npz (fixtures/torch_official_camera; README tolerances: outputs rtol 1e-4 /
# atol 1e-4 through the 3-D U-Nets and the VoxFormer encoder, losses rtol 1e-5, integer outputs exact)

CAMERA_FIXTURE = "voxdet_camera_e2e"


def _camera_fixture_path():
    from conftest import in_ci

    path = fixtures_dir().parent / "torch_official_camera" / f"{CAMERA_FIXTURE}.npz"
    if not path.is_file():
        if in_ci():
            pytest.fail(f"official camera fixture {path} not found")
        pytest.skip(f"official camera fixture {path} not found")
    return path


@pytest.fixture(scope="module")
def cam_e2e():
    with np.load(_camera_fixture_path(), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def cam_model(cam_e2e):
    sd = state_dict_from_fixture(cam_e2e)
    return from_torch(sd, config_from_official(str(cam_e2e["meta_json"]), state_dict=sd))


@pytest.mark.slow
def test_camera_train_parity_losses_and_grads(cam_e2e, cam_model):
    """forward_train (BN batch statistics, the aux head on img_voxel_feats, the car filter) + the official losses
    with the fixture's loss weights (CE 3 / sem 1 / geo 1 / reg 1 / aux 0.2), and d(loss_total)/d(param) of the
    VoxFormer head and both heads (gsd/*), in one compile."""
    rows = parity.run_train_parity(cam_model, cam_e2e, grads=True)
    table = parity.format_rows(rows)
    names = {r.name for r in rows}
    meta_losses = json.loads(str(cam_e2e["meta_json"]))["losses"]
    assert {f"out/train/{k}" for k in meta_losses} | {"out/train/loss_total", "out/train/gt_occ_refined"} <= names
    assert sum(n.startswith("gsd/") for n in names) == 128
    assert all(r.ok for r in rows), table


def test_camera_cli_convert_and_parity(tmp_path, capsys, cam_e2e):
    """The whole camera detector through the CLI: convert the official state dict, then parity of every eval
    output and intermediate (one compile). (The way back, ``to_torch``, is bit-exact on the full-size camera key
    set in test_convert.py; ``convert --to-torch`` itself is model-agnostic and run above with VoxDet-L: a second
    restore of this work directory would add ~40 s.)"""
    ref = _camera_fixture_path()
    sd = state_dict_from_fixture(cam_e2e)
    src = write_state_dict(sd, tmp_path / "official.safetensors")  # keys "model.*", no torch needed
    out = tmp_path / "converted"
    assert cli.main(["convert", "--from-torch", str(src), "--official-config", str(ref), "--out", str(out)]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["params"] == 7_597_590
    assert cli.main(["parity", "--ckpt", str(out), "--reference", str(ref), "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    rows = {r["name"]: r for r in (json.loads(x) for x in lines if x.startswith("{"))}
    assert set(rows) == {
        "out/eval/cls_logits_lowres", "out/eval/output_bbox", "out/eval/pred", "mid/eval/context",
        "mid/eval/depth_b0", "mid/eval/lss_volume", "mid/eval/proposal", "mid/eval/img_voxel_feats",
    }  # fmt: skip
    assert all(r["ok"] for r in rows.values()) and lines[-1] == "parity: 8/8 within tolerance", lines
    assert rows["out/eval/pred"]["max_abs"] == 0 and rows["mid/eval/proposal"]["max_abs"] == 0
    assert rows["out/eval/output_bbox"]["max_abs"] < 1e-5 and rows["out/eval/cls_logits_lowres"]["max_rel"] < 1e-5

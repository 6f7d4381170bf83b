"""Importing timm ``resnet50d.a1_in1k`` weights into CustomResNet: timm-keyed state dicts written as timm publishes
them (``.safetensors``, ``.pth``) at the fixture's reduced widths load onto exactly the official fixture's
parameters; the released key set; strict accounting and clear errors for files that do not fit.

The timm key names are written here by hand from ``timm/models/resnet.py`` (``conv1.*``, ``bn1.*``,
``layer1..4.*``, ``fc.*``), independently of the map in ``voxdet_jax.porting.timm``.
"""

from __future__ import annotations

import functools
import re
import sys

import jax
import numpy as np
import pytest
from conftest import REPO_ROOT, assert_close, in_ci, optional_import, to_channels_first, to_channels_last, torch_or_skip
from flax import nnx

from voxdet_jax.nn.image_backbone import CustomResNet
from voxdet_jax.porting.convert import official_key_shapes
from voxdet_jax.porting.timm import (
    convert_timm_state_dict,
    load_timm_into,
    load_timm_resnet50d,
    official_to_timm_key,
    timm_to_official_key,
)
from voxdet_jax.porting.torch_state import export_torch_state_dict, state_dict_from_fixture

CAMERA = "../torch_official_camera/"
KEYS_FILE = REPO_ROOT.parent / "shared" / "spec" / "official_state_dict_keys.txt"
FIXTURE_KW = dict(stem_width=8, channels=(4, 8, 16, 32))


def _to_timm(official_key: str) -> str:
    """Hand-written: the timm name of an official CustomResNet key."""
    key = re.sub(r"^norm1\.", "bn1.", official_key)
    return re.sub(r"^res_layers\.(\d)\.", lambda m: f"layer{int(m.group(1)) + 1}.", key)


@functools.cache
def _fixture_sd() -> dict[str, np.ndarray]:
    from conftest import load_fixture

    return state_dict_from_fixture(load_fixture(CAMERA + "img_backbone"))


def _timm_sd(num_features: int = 128, *, with_counters: bool = True) -> dict[str, np.ndarray]:
    """The fixture's parameters under timm's names, plus timm's ImageNet classifier."""
    sd = {_to_timm(k): v for k, v in _fixture_sd().items() if with_counters or not k.endswith("num_batches_tracked")}
    rng = np.random.default_rng(0)
    sd["fc.weight"] = rng.standard_normal((1000, num_features), dtype=np.float32)
    sd["fc.bias"] = rng.standard_normal((1000,), dtype=np.float32)
    return sd


@functools.cache
def _abstract_parts():
    return nnx.split(nnx.eval_shape(lambda: CustomResNet(**FIXTURE_KW, rngs=nnx.Rngs(0))))


def _model() -> CustomResNet:
    """A fresh abstract fixture-width backbone (new Variables each call; traced once)."""
    graphdef, state = _abstract_parts()
    return nnx.merge(graphdef, jax.tree.map(lambda x: x, state))


def _assert_equals_fixture(got: dict[str, np.ndarray], prefix: str = ""):
    want = _fixture_sd()
    assert set(got) == {prefix + k for k in want}
    for k, v in want.items():
        assert got[prefix + k].dtype == v.dtype, k
        np.testing.assert_array_equal(got[prefix + k], v, err_msg=k)


def test_key_map_round_trip_on_the_released_keys():
    """Every official img_backbone key (spec key file) has a timm name and back; the released backbone's keys and
    torch shapes are exactly the spec's."""
    if not KEYS_FILE.is_file():
        (pytest.fail if in_ci() else pytest.skip)(f"{KEYS_FILE} not found")
    spec = {
        k.removeprefix("model.img_backbone."): shape
        for k, (shape, _) in official_key_shapes(KEYS_FILE, "VoxDet camera").items()
        if k.startswith("model.img_backbone.")
    }
    assert len(spec) == 330
    for k in spec:
        assert official_to_timm_key(k) == _to_timm(k)
        assert timm_to_official_key(_to_timm(k)) == k
    assert timm_to_official_key("fc.weight") is None and timm_to_official_key("fc.bias") is None
    # the released widths: a full-size timm state dict (zeros, broadcast) converts onto exactly the spec's keys
    timm_sd = {_to_timm(k): np.broadcast_to(np.zeros((), np.float32), s) for k, s in spec.items()}
    timm_sd = {k: (np.zeros((), np.int64) if k.endswith("tracked") else v) for k, v in timm_sd.items()}
    timm_sd["fc.weight"] = np.broadcast_to(np.zeros((), np.float32), (1000, 2048))
    timm_sd["fc.bias"] = np.zeros((1000,), np.float32)
    result = convert_timm_state_dict(timm_sd, prefix="img_backbone.")
    assert {k: v.shape for k, v in result.state_dict.items()} == {
        "img_backbone." + k: tuple(s) for k, s in spec.items()
    }
    assert result.dropped == ("fc.bias", "fc.weight") and result.filled == ()


@pytest.mark.parametrize("suffix", [".safetensors", ".pth"])
def test_timm_file_loads_onto_the_fixture_parameters(tmp_path, suffix):
    path = tmp_path / f"model{suffix}"
    sd = _timm_sd()
    if suffix == ".safetensors":
        from safetensors.numpy import save_file

        save_file(sd, str(path))  # as the timm hub's model.safetensors: flat timm keys
    else:
        torch = torch_or_skip()
        torch.save({k: torch.from_numpy(np.array(v)) for k, v in sd.items()}, str(path))  # a timm release .pth
    _assert_equals_fixture(load_timm_resnet50d(path, _model()))
    _assert_equals_fixture(load_timm_resnet50d(path, _model(), prefix="img_backbone."), "img_backbone.")
    m = _model()
    result = load_timm_into(m, path)
    assert result.dropped == ("fc.bias", "fc.weight") and result.filled == ()
    assert "dropped 2 classifier keys" in result.summary()
    _assert_equals_fixture(export_torch_state_dict(m))


def test_wrapped_and_counterless_state_dicts():
    """A ``{"state_dict": ...}`` wrapper and a ``module.`` prefix are accepted; absent num_batches_tracked -> 0."""
    sd = _timm_sd(with_counters=False)
    result = convert_timm_state_dict({"state_dict": {"module." + k: v for k, v in sd.items()}}, _model())
    assert len(result.filled) == sum(k.endswith("num_batches_tracked") for k in _fixture_sd())
    for k in result.filled:
        assert result.state_dict[k].dtype == np.int64 and result.state_dict[k] == 0
    want = {k: v for k, v in _fixture_sd().items() if not k.endswith("num_batches_tracked")}
    for k, v in want.items():
        np.testing.assert_array_equal(result.state_dict[k], v, err_msg=k)
    assert "set to 0" in result.summary()


def test_files_that_do_not_fit(tmp_path):
    from safetensors.numpy import save_file

    def write(sd, name="bad.safetensors"):
        save_file(sd, str(tmp_path / name))
        return tmp_path / name

    sd = _timm_sd()
    missing = {k: v for k, v in sd.items() if k != "layer3.2.conv2.weight"}
    with pytest.raises(ValueError, match=r"missing keys \(1\): layer3\.2\.conv2\.weight"):
        load_timm_resnet50d(write(missing), _model())
    extra = dict(sd, **{"head.weight": np.zeros((3,), np.float32)})
    with pytest.raises(ValueError, match=r"unexpected keys \(1\): head\.weight"):
        load_timm_resnet50d(write(extra), _model())
    wrong = dict(sd, **{"bn1.weight": np.zeros((17,), np.float32)})
    with pytest.raises(
        ValueError, match=r"(?s)bad\.safetensors.*bn1\.weight: expected torch shape \(16,\), got \(17,\)"
    ):
        load_timm_resnet50d(write(wrong), _model())
    # the fixture-width file against the released widths: every shape is reported, the widths are named
    with pytest.raises(ValueError, match=r"CustomResNet\(stem_width=32, channels=\(64, 128, 256, 512\)"):
        load_timm_resnet50d(write(sd))
    with pytest.raises(ValueError, match="module must be a CustomResNet"):
        load_timm_into(object(), write(sd))
    broken = tmp_path / "broken.safetensors"
    broken.write_bytes(write(sd).read_bytes()[:1000])
    with pytest.raises(ValueError, match="broken.safetensors.*not a readable safetensors file"):
        load_timm_resnet50d(broken, _model())
    with pytest.raises(FileNotFoundError, match="nothing.safetensors"):
        load_timm_resnet50d(tmp_path / "nothing.safetensors", _model())
    with pytest.raises(ValueError, match="unknown format '.h5'"):
        (tmp_path / "w.h5").write_bytes(b"x")
        load_timm_resnet50d(tmp_path / "w.h5", _model())


def test_pth_without_torch_says_torch_is_needed(tmp_path, monkeypatch):
    path = tmp_path / "resnet50d_a1_0-e20cff14.pth"
    path.write_bytes(b"not read")
    monkeypatch.setitem(sys.modules, "torch", None)  # import torch -> ImportError
    with pytest.raises(ValueError, match=r"resnet50d_a1_0-e20cff14\.pth.*needs torch"):
        load_timm_resnet50d(path, _model())


def test_live_timm_model_round_trip(tmp_path):
    """Where timm is installed: a real timm resnet50d (reduced widths) saved as timm saves it, imported, and run in
    eval mode gives timm's stage outputs. (Not in CI, which has no timm; done once with timm 1.0.31 at the released
    widths: 330 tensors, 23,527,264 parameters, stage outputs within 7e-6 of timm's.)"""
    torch = torch_or_skip()
    timm = optional_import("timm", "timm is not installed")
    from safetensors.torch import save_file

    torch.manual_seed(0)
    tm = timm.create_model("resnet50d", pretrained=False, drop_path_rate=0.5, **FIXTURE_KW)
    with torch.no_grad():
        for p in tm.parameters():
            p.add_(0.1 * torch.randn_like(p))  # timm zero-inits bn3.weight: make every parameter matter
    save_file({k: v.contiguous() for k, v in tm.state_dict().items()}, str(tmp_path / "model.safetensors"))
    m = _model()
    load_timm_into(m, tmp_path / "model.safetensors")
    x = torch.randn(1, 3, 64, 96)
    tm.eval()
    with torch.no_grad():
        y, want = tm.maxpool(tm.act1(tm.bn1(tm.conv1(x)))), []
        for layer in (tm.layer1, tm.layer2, tm.layer3, tm.layer4):
            y = layer(y)
            want.append(y.numpy())
    m.eval()
    graphdef, params, rest = nnx.split(m, nnx.Param, ...)
    with jax.default_matmul_precision("highest"):
        got = jax.jit(lambda p, v: nnx.merge(graphdef, p, rest)(v))(params, to_channels_last(x.numpy()))
    for i, (g, w) in enumerate(zip(got, want, strict=True)):
        assert_close(f"l{i}", to_channels_first(g), w, 1e-4, 1e-5 * max(float(np.abs(w).max()), 1.0))

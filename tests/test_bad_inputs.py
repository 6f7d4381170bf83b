"""Bad inputs, one table: every reader of ``voxdet_jax.data`` (and the porting readers) and every command that reads
files, each given a broken file, must answer with a one-line error that names the file (the argument, for array
functions) and says what is wrong -- on the command line as ``voxdet-jax CMD: error: ...`` with exit status 2 and
no traceback -- or with a documented, counted repair (a one-line warning with the count and the first file).

To add a case append a :class:`Case` to :data:`CASES`: how to make the bad file under a temporary folder (``make``
returns the path the message must name), the call (a library call, or the command's argv run in-process through
``voxdet_jax.cli.main``) and a fragment of the expected message. ``never_reached`` names functions of
``voxdet_jax.train.loop`` the command must not get to (the check has to come before the expensive work).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from voxdet_jax.cli import main
from voxdet_jax.data import semantickitti as sk
from voxdet_jax.data import submission as sub

G = (8, 8, 8)  # the grid of the library cases
OLD_GRID = (32, 32, 16)  # the file grid of the previous release's work directory (16x16x8 labels, downsample 2)
TINY_GRID = (256, 256, 32)  # the file grid of the tiny_synthetic preset (train's data check)
ASSET = Path(__file__).resolve().parent / "assets" / "previous_release" / "workdir"


@dataclasses.dataclass(frozen=True)
class Case:
    """One bad input. Exactly one of ``call`` (library) and ``argv`` (command line) is given.

    Attributes:
      id: the test id.
      make: ``make(tmp) -> Path`` writes the bad input under ``tmp``; the message must name the returned path.
      expect: a fragment of the message.
      call: ``call(bad, tmp)``, expected to raise ``error``.
      argv: ``argv(bad, tmp) -> list[str]`` for ``voxdet-jax``, expected to exit 2 with one error line.
      error: the exception type of a library call.
      names: what the message must contain instead of the path (the argument of an array function).
      warning: the call succeeds and prints a one-line counted warning containing ``expect`` (a repair).
      never_reached: names in ``voxdet_jax.train.loop`` the command must fail before.
      after: ``after(tmp)``: further checks (e.g. nothing was written).
    """

    id: str
    make: Callable[[Path], Path]
    expect: str
    call: Callable[[Path, Path], Any] | None = None
    argv: Callable[[Path, Path], list[str]] | None = None
    error: type[BaseException] = ValueError
    names: str | None = None
    warning: bool = False
    never_reached: tuple[str, ...] = ()
    after: Callable[[Path], None] | None = None


# ---------------------------------------------------------------------------------------------------------------
# Making bad files


def _frame(root: Path, seq="08", grid=G, *, raw=None, labels=True, points=None) -> sk.SemanticKittiLayout:
    """One real frame 000000 of ``seq`` (raw ids ``raw``, default all empty) under ``root``."""
    layout = sk.SemanticKittiLayout(root, grid_shape=grid)
    pts = np.array([[5.0, 0.0, 0.0, 0.5], [10.0, 2.0, 1.0, 0.2]], np.float32) if points is None else points
    gt = {"raw_label": np.zeros(grid, np.uint16) if raw is None else raw, "invalid": np.zeros(grid)} if labels else {}
    layout.write_frame(seq, 0, occupancy=np.zeros(grid), points=pts, **gt)
    return layout


def _sparse_tree(root: Path, grid=TINY_GRID) -> sk.SemanticKittiLayout:
    """Frames 00/000000 and 08/000000 whose files have the right sizes (sparse; contents never read)."""
    x, y, z = grid
    layout = sk.SemanticKittiLayout(root, grid_shape=grid)
    for seq in ("00", "08"):
        for ext, size in (("bin", x * y * z // 8), ("invalid", x * y * z // 8), ("label", x * y * z * 2)):
            p = layout.voxel_path(seq, 0, ext)
            p.parent.mkdir(parents=True, exist_ok=True)
            with open(p, "wb") as f:
                f.truncate(size)
        layout.velodyne_path(seq, 0).parent.mkdir(parents=True, exist_ok=True)
        layout.velodyne_path(seq, 0).write_bytes(np.zeros((10, 4), np.float32).tobytes())
    return layout


def _raw400(tmp: Path, grid=G, seq="08") -> Path:
    layout = _frame(tmp / "ds", seq, grid, raw=np.full(grid, 400, np.uint16))
    return layout.voxel_path(seq, 0, "label")


def _write(name: str, data: bytes) -> Callable[[Path], Path]:
    def make(tmp: Path) -> Path:
        (tmp / name).write_bytes(data)
        return tmp / name

    return make


def _npy(name: str, arr: np.ndarray) -> Callable[[Path], Path]:
    def make(tmp: Path) -> Path:
        np.save(tmp / name, arr, allow_pickle=True)
        return tmp / name

    return make


def _safetensors(name: str, **arrays: np.ndarray) -> Callable[[Path], Path]:
    def make(tmp: Path) -> Path:
        from safetensors.numpy import save_file

        save_file(arrays, str(tmp / name))
        return tmp / name

    return make


def _npz(name: str, **arrays: np.ndarray) -> Callable[[Path], Path]:
    def make(tmp: Path) -> Path:
        np.savez(tmp / name, **arrays)
        return tmp / name

    return make


OBJECTS = np.array([{"a": 1}], dtype=object)  # an object array: loading it means unpickling
CORRUPT_NPY = b"\x93NUMPY\xff\xffgarbage"


def _truncated(path_of: Callable[[sk.SemanticKittiLayout], Path], keep: int = 10) -> Callable[[Path], Path]:
    def make(tmp: Path) -> Path:
        p = path_of(_frame(tmp / "ds"))
        p.write_bytes(p.read_bytes()[:keep])
        return p

    return make


def _pretrain_workdir(tmp: Path) -> Path:
    """A depth-pretraining work directory (its config and a placeholder checkpoint folder: predict refuses the run
    from its config alone, before any restore)."""
    from voxdet_jax.configs import get_experiment
    from voxdet_jax.train.checkpoint import write_config

    work = tmp / "pretrain"
    (work / "checkpoints" / "latest" / "2").mkdir(parents=True)
    (work / "checkpoints" / "latest" / "2" / "placeholder").write_text("")
    write_config(work, get_experiment("tiny_depth_pretrain_synthetic").to_json())
    return work


def _float64_scan(tmp: Path) -> Path:
    p = tmp / "scan.bin"
    np.array([[5.0, 1.0, 0.5, 0.3], [12.5, -3.0, 1.0, 0.9]], np.float64).tofile(p)
    return p


def _nan_remission(tmp: Path) -> Path:
    pts = np.array([[5.0, 0.0, 0.0, np.nan], [10.0, 2.0, 1.0, 0.2]], np.float32)  # in range, remission NaN
    return _frame(tmp / "ds", points=pts).velodyne_path("08", 0)


_TINY_STATE = {"w": np.linspace(-1, 1, 4096, dtype=np.float32).reshape(64, 64), "b": np.arange(8, dtype=np.float32)}


def _flipped_checkpoint(tmp: Path) -> Path:
    """A checkpoint (step 1) with 4 KiB flipped in the middle of its largest data file."""
    from voxdet_jax.train.checkpoint import Checkpointer

    ck = Checkpointer(tmp / "run")
    ck.save(1, _TINY_STATE, {"pos": 1}, {"step": 1})
    ck.close()
    step = tmp / "run" / "checkpoints" / "latest" / "1"
    data = max((p for p in (step / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    raw = bytearray(data.read_bytes())
    mid = len(raw) // 2
    raw[mid : mid + 4096] = bytes(b ^ 0xFF for b in raw[mid : mid + 4096])
    data.write_bytes(bytes(raw))
    return step


def _restore_tiny(tmp: Path):
    from voxdet_jax.train.checkpoint import Checkpointer, abstract_like

    ck = Checkpointer(tmp / "run", read_only=True)
    try:
        return ck.restore(abstract_like(_TINY_STATE))
    finally:
        ck.close()


def _point_label_mismatch(tmp: Path) -> Path:
    layout = _frame(tmp / "ds")
    sk.write_point_labels(layout.point_label_path("08", 0), np.zeros(5, np.uint16))  # the scan has 2 points
    return layout.point_label_path("08", 0)


def _old_style_test_tree(tmp: Path) -> Path:
    """Test sequences 11..21 whose voxels/ also hold ground truth (what `synth` wrote before): a zip of their
    predictions that the official validator rejects ("unneeded predictions")."""
    for s in sub.TEST_SEQUENCES:
        _frame(tmp / "ds", s, raw=np.zeros(G, np.uint16))
        sub.write_prediction(tmp / "pred", s, 0, np.zeros(G, np.uint8), grid_shape=G)
    return sub.make_submission_zip(tmp / "pred", tmp / "old.zip")  # without dataset_root nothing is checked


def _old_style_test_voxels(tmp: Path) -> Path:
    _old_style_test_tree(tmp)
    return tmp / "ds" / "sequences" / "11" / "voxels"


def _kitti360_preprocessed(arr_or_bytes) -> Callable[[Path], Path]:
    def make(tmp: Path) -> Path:
        from voxdet_jax.data.kitti360 import Kitti360Layout

        p = Kitti360Layout(tmp / "k360", label_root=tmp / "labels", grid_shape=G).preprocessed_path(9, 0)
        p.parent.mkdir(parents=True)
        if isinstance(arr_or_bytes, bytes):
            p.write_bytes(arr_or_bytes)
        else:
            np.save(p, arr_or_bytes, allow_pickle=True)
        return p

    return make


def _kitti360_raw400(tmp: Path) -> Path:
    from voxdet_jax.data.kitti360 import Kitti360Layout

    layout = Kitti360Layout(tmp / "k360", grid_shape=G)
    sk.write_label(layout.voxel_path(9, 0, "label"), np.full(G, 400, np.uint16))
    sk.write_bitfile(layout.voxel_path(9, 0, "invalid"), np.zeros(G))
    return layout.voxel_path(9, 0, "label")


def _cache(tmp: Path, *, labels: bytes | None = None, index: str | None = None) -> Path:
    from voxdet_jax.data.cache import build_label_cache

    layout = _frame(tmp / "ds")
    build_label_cache(layout, tmp / "cache", [("08", "000000")])
    if labels is not None:
        (tmp / "cache" / "labels.npy").write_bytes(labels)
        return tmp / "cache" / "labels.npy"
    (tmp / "cache" / "index.json").write_text(index)
    return tmp / "cache" / "index.json"


def _evil_ckpt(tmp: Path) -> Path:
    torch = pytest.importorskip("torch")
    p = tmp / "evil.ckpt"
    torch.save({"state_dict": {"a": _Evil()}}, p)
    return p


class _Evil:  # what a malicious checkpoint pickles: a call run on load
    def __reduce__(self):
        return (os.system, ("echo this should never run",))


def _workdir(tmp: Path) -> Path:
    """A copy of the previous release's work directory (a committed checkpoint of a 16x16x8 model)."""
    shutil.copytree(ASSET, tmp / "wd")
    return tmp / "wd"


def _unwritable(tmp: Path) -> Path:
    """A folder that cannot be created (its parent is not writable): a read-only folder, or as root (who may
    write anywhere permissions are concerned) a place in /sys."""
    if os.geteuid() != 0:
        ro = tmp / "read-only"
        ro.mkdir()
        ro.chmod(0o555)
        return ro / "out"
    for parent in ("/sys", "/proc"):
        try:
            fd, probe = tempfile.mkstemp(dir=parent)
        except OSError:
            return Path(parent) / "voxdet-test-out"
        os.close(fd)
        os.unlink(probe)
    pytest.skip("no unwritable folder on this machine")


def _nothing_written(path: str) -> Callable[[Path], None]:
    def check(tmp: Path) -> None:
        assert not (tmp / path).exists(), f"{path} was written"

    return check


def _train_args(bad: Path, tmp: Path, *extra: str) -> list[str]:
    return ["train", "--workdir", str(tmp / "w"), "--data", str(bad), *extra]


# ---------------------------------------------------------------------------------------------------------------
# The cases


def _camera_frame(tmp: Path, *, image: bool = True, drop: str | None = None) -> sk.SemanticKittiLayout:
    """Frame 08/000000 of ``_frame`` with a camera: a 6x8 ``image_2`` PNG, its stereo depth and a calib.txt
    (without the key ``drop``)."""
    from PIL import Image

    layout = _frame(tmp / "ds")
    cal = {k: np.eye(4) for k in sk.CALIB_KEYS}
    sk.write_calib(layout.calib_path("08"), cal)
    if drop is not None:
        text = layout.calib_path("08").read_text().splitlines()
        layout.calib_path("08").write_text("\n".join(ln for ln in text if not ln.startswith(drop + ":")) + "\n")
    if image:
        layout.image_path("08", 0).parent.mkdir(parents=True, exist_ok=True)
        rgb = np.random.default_rng(0).integers(0, 256, (6, 8, 3), dtype=np.uint8)
        Image.fromarray(rgb).save(layout.image_path("08", 0))
    layout.stereo_depth_path("08", 0).parent.mkdir(parents=True, exist_ok=True)
    np.save(layout.stereo_depth_path("08", 0), np.ones((6, 8), np.float32))
    return layout


def _truncated_png(tmp: Path) -> Path:
    p = _camera_frame(tmp).image_path("08", 0)
    p.write_bytes(p.read_bytes()[:100])  # cut in the image data
    return p


def _camera_source(tmp: Path):
    return _pipeline().SemanticKittiCameraSource(tmp / "ds", "val", grid_shape=G)


def _camera():
    from voxdet_jax.data import camera

    return camera


def _lib(fn: Callable[..., Any]) -> Callable[[Path, Path], Any]:
    return lambda bad, tmp: fn(bad)


CASES: list[Case] = [
    # voxdet_jax.data.semantickitti
    Case("sk-bitfile-truncated", _truncated(lambda lay: lay.voxel_path("08", 0, "invalid")), "is truncated",
         call=_lib(lambda p: sk.read_bitfile(p, G))),
    Case("sk-label-truncated", _truncated(lambda lay: lay.voxel_path("08", 0, "label")), "expected 1024 bytes",
         call=_lib(lambda p: sk.read_label(p, G))),
    Case("sk-points-truncated", _truncated(lambda lay: lay.velodyne_path("08", 0), keep=20), "not a multiple of 16",
         call=_lib(sk.read_points)),
    Case("sk-points-float64", _float64_scan, "holds float64 rows", call=_lib(sk.read_points)),
    Case("sk-point-labels-size", _write("p.label", b"\0" * 6), "expected a multiple of 4 bytes",
         call=_lib(sk.read_point_labels)),
    Case("sk-calib-not-numbers", _write("calib.txt", b"P0: 1 2 x\n"), "line 1", call=_lib(sk.read_calib)),
    Case("sk-poses-not-numbers", _write("poses.txt", b"1 0 0 0 0 1 0 0 0 0 1 nan?\n"), "line 1",
         call=_lib(sk.read_poses)),
    Case("sk-instances-truncated", _write("000000.inst", b"\0" * 10), "expected 1024 bytes",
         call=_lib(lambda p: sk.read_instances(p, G))),
    Case("sk-instances-missing", lambda t: t / "000000.inst", "not found", error=FileNotFoundError,
         call=_lib(lambda p: sk.read_instances(p, G))),
    Case("sk-load-target-raw-400", _raw400, "raw ids [400] outside 0..358",
         call=lambda bad, tmp: sk.SemanticKittiLayout(tmp / "ds", grid_shape=G).load_target("08", 0)),
    Case("sk-points-vs-point-labels", _point_label_mismatch, "holds 2 float32 points",
         call=lambda bad, tmp: sk.SemanticKittiLayout(tmp / "ds", grid_shape=G).load_points("08", 0)),
    # voxdet_jax.data.kitti360
    Case("k360-mask-size", _write("m.invalid", b"\0" * 7), "expected 512 bytes",
         call=_lib(lambda p: _kitti360().read_voxel_mask(p, G))),
    Case("k360-preprocessed-objects", _kitti360_preprocessed(OBJECTS), "refused for safety",
         call=lambda bad, tmp: _k360(tmp).load_preprocessed(9, 0)),
    Case("k360-preprocessed-corrupt", _kitti360_preprocessed(CORRUPT_NPY), "truncated or corrupt",
         call=lambda bad, tmp: _k360(tmp).load_preprocessed(9, 0)),
    Case("k360-preprocessed-values", _kitti360_preprocessed(np.full(G, 40, np.uint8)), "values [40]",
         call=lambda bad, tmp: _k360(tmp).load_preprocessed(9, 0)),
    Case("k360-load-target-raw-400", _kitti360_raw400, "raw ids [400]",
         call=lambda bad, tmp: _k360(tmp).load_target(9, 0)),
    # voxdet_jax.data.cache
    Case("cache-array-corrupt", lambda t: _cache(t, labels=CORRUPT_NPY), "corrupt or truncated",
         call=lambda bad, tmp: _cache_open(tmp)),
    Case("cache-index-json", lambda t: _cache(t, index="{not json"), "not valid JSON",
         call=lambda bad, tmp: _cache_open(tmp)),
    # voxdet_jax.data.submission
    Case("sub-prediction-truncated", _write("000000.label", b"\0" * 10), "truncated",
         call=_lib(lambda p: sub.read_prediction(p, grid_shape=G))),
    Case("sub-prediction-raw-400", _raw400, "raw ids [400]", call=_lib(lambda p: sub.read_prediction(p, grid_shape=G))),
    Case("sub-zip-official-rejects", _old_style_test_tree, "unneeded predictions",
         call=lambda bad, tmp: sub.validate_submission_zip(bad, tmp / "ds")),
    Case("sub-zip-corrupt", _write("s.zip", b"PK\x03\x04 not really"), "not a readable zip",
         call=lambda bad, tmp: sub.validate_submission_zip(bad, tmp)),
    Case("sub-make-zip-test-tree-with-gt", _old_style_test_voxels, "entries besides the .bin files",
         call=lambda bad, tmp: sub.make_submission_zip(tmp / "pred", tmp / "new.zip", dataset_root=tmp / "ds"),
         after=_nothing_written("new.zip")),
    # voxdet_jax.data.synthetic
    Case("synth-fault-masks-objects", _npz("f.faults.npz", smear=OBJECTS, isolated=np.zeros(G, bool)),
         "refused for safety", call=_lib(lambda p: _synthetic().load_fault_masks(p))),
    Case("synth-fault-masks-corrupt", _write("f.faults.npz", b"PK\x03\x04junk"), "truncated or corrupt",
         call=_lib(lambda p: _synthetic().load_fault_masks(p))),
    Case("synth-fault-masks-missing", _npz("f.faults.npz", smear=np.zeros(G, bool)), "missing entries ['isolated']",
         call=_lib(lambda p: _synthetic().load_fault_masks(p))),
    # voxdet_jax.data.npfile, pipeline, lidar, render
    Case("npfile-npz-as-npy", _npz("a.npy.npz", a=np.zeros(3)), "expected one .npy array",
         call=_lib(lambda p: _npfile().load_npy(p))),
    Case("pipeline-source-truncated-label", _truncated(lambda lay: lay.voxel_path("08", 0, "label")),
         "truncated or another grid", call=lambda bad, tmp: _pipeline().SemanticKittiSource(tmp / "ds", "val", grid_shape=G)),
    Case("pipeline-source-instances-missing", lambda t: _frame(t / "ds").voxel_path("08", 0, "inst"),
         "need voxels/*.inst", error=FileNotFoundError,
         call=lambda bad, tmp: _pipeline().SemanticKittiSource(tmp / "ds", "val", grid_shape=G, with_instances=True)),
    # voxdet_jax.data.camera (and the camera source)
    Case("camera-image-truncated", _truncated_png, "is truncated or not a readable image",
         call=lambda bad, tmp: _camera_source(tmp)[0]),
    Case("camera-image-missing", lambda t: _camera_frame(t, image=False).image_path("08", 0), "frame 08/000000",
         error=FileNotFoundError, call=lambda bad, tmp: _camera_source(tmp)),
    Case("camera-depth-wrong-shape", _npy("d.npy", np.ones((6, 7), np.float32)), "expected shape the image's",
         call=_lib(lambda p: _camera().read_stereo_depth(p, (6, 8)))),
    Case("camera-depth-objects", _npy("d.npy", OBJECTS), "refused for safety",
         call=_lib(lambda p: _camera().read_stereo_depth(p))),
    Case("camera-calib-without-p2", lambda t: _camera_frame(t, drop="P2").calib_path("08"), "missing ['P2']",
         call=lambda bad, tmp: _camera_source(tmp)),
    Case("lidar-points-shape", lambda t: t, "points: expected shape (N, 4)", names="points",
         call=lambda bad, tmp: _lidar().preprocess_points(np.zeros((5, 3), np.float32), max_points=4)),
    Case("render-labels-shape", lambda t: t, "labels: expected shape (X, Y, Z)", names="labels",
         call=lambda bad, tmp: _render().render_bev(np.zeros((4, 4), np.uint8))),
    Case("render-labels-out-of-range", lambda t: t, "got values in [-1, 300]", names="pred",
         call=lambda bad, tmp: _render().error_volume(np.zeros(G, np.int32), np.r_[-1, 300, np.zeros(510, int)]
                                                      .reshape(G))),
    # voxdet_jax.porting readers
    Case("porting-state-dict-pickle", _evil_ckpt, "refuses for safety",
         call=_lib(lambda p: _checkpoints().read_state_dict(p))),
    Case("porting-state-dict-objects", _npz("sd.npz", a=OBJECTS), "refused for safety",
         call=_lib(lambda p: _checkpoints().read_state_dict(p))),
    Case("porting-timm-not-resnet50d", _safetensors("model.safetensors", **{"head.weight": np.zeros((2, 2), np.float32)}),
         "not timm resnet50d.a1_in1k weights", call=_lib(lambda p: _timm().load_timm_resnet50d(p))),
    # voxdet_jax.train.loop: checked before the expensive work
    Case("loop-predict-unwritable-out", _unwritable, "is not writable", error=PermissionError,
         call=lambda bad, tmp: _loop().predict(_workdir(tmp), bad)),
    Case("loop-train-truncated-train-label", lambda t: _truncated_train_label(t), "truncated or another grid",
         call=lambda bad, tmp: _loop().train(_tiny_cfg(tmp / "ds"), tmp / "w", progress=False),
         after=_nothing_written("w")),
    # the command line
    Case("cli-evaluate-raw-400", lambda t: _raw400(t, OLD_GRID), "raw ids [400]",
         argv=lambda bad, tmp: ["evaluate", "--ckpt", str(_workdir(tmp)), "--data", str(tmp / "ds")]),
    Case("cli-predict-unwritable-out", _unwritable, "is not writable", never_reached=("predict",),
         argv=lambda bad, tmp: ["predict", "--ckpt", str(_workdir(tmp)), "--out", str(bad)]),
    Case("cli-predict-submission-test-tree-with-gt", lambda t: _old_tree_at(t, OLD_GRID), "entries besides the .bin",
         never_reached=("predict",),
         argv=lambda bad, tmp: ["predict", "--ckpt", str(_workdir(tmp)), "--data", str(tmp / "ds"), "--split", "test",
                                "--out", str(tmp / "p"), "--submission"]),  # fmt: skip
    Case("cli-audit-raw-400", _raw400, "raw ids [400]",
         argv=lambda bad, tmp: ["audit-labels", str(tmp / "ds"), "--grid", "8,8,8", "--out", str(tmp / "a"),
                                "--no-progress"]),  # fmt: skip
    Case("cli-audit-unwritable-out", _unwritable, "is not writable",
         argv=lambda bad, tmp: ["audit-labels", str(_frame(tmp / "ds").root), "--out", str(bad)]),
    Case("cli-render-raw-400", _raw400, "raw ids [400]",
         argv=lambda bad, tmp: ["render", "--labels", str(bad), "--grid", "8,8,8", "--out", str(tmp / "r.png")]),
    Case("cli-render-objects", _npy("o.npy", OBJECTS), "refused for safety",
         argv=lambda bad, tmp: ["render", "--labels", str(bad), "--out", str(tmp / "r.png")]),
    Case("cli-render-pickle", _write("p.npy", b"\x80\x04K\x01."), "refused for safety",
         argv=lambda bad, tmp: ["render", "--labels", str(bad), "--out", str(tmp / "r.png")]),
    Case("cli-render-corrupt", _write("c.npy", CORRUPT_NPY), "truncated or corrupt",
         argv=lambda bad, tmp: ["render", "--labels", str(bad), "--out", str(tmp / "r.png")]),
    Case("cli-render-empty", _npy("e.npy", np.zeros((0, 0, 0), np.uint8)), "non-empty",
         argv=lambda bad, tmp: ["render", "--labels", str(bad), "--out", str(tmp / "r.png")]),
    Case("cli-render-not-learning-ids", _npy("v.npy", np.full(G, 300, np.int32)), "hold [300], not learning ids",
         argv=lambda bad, tmp: ["render", "--labels", str(bad), "--out", str(tmp / "r.png")],
         after=_nothing_written("r.png")),
    Case("cli-render-offsets-objects", _npy("off.npy", OBJECTS), "refused for safety",
         argv=lambda bad, tmp: ["render", "--labels", str(_npy("l.npy", np.zeros(G, np.uint8))(tmp)), "--offsets",
                                str(bad), "--out", str(tmp / "r.png")]),  # fmt: skip
    Case("cli-render-unwritable-out", _unwritable, "is not writable",
         argv=lambda bad, tmp: ["render", "--labels", str(_npy("l.npy", np.zeros(G, np.uint8))(tmp)), "--out",
                                str(bad / "r.png")]),  # fmt: skip
    Case("cli-render-instances-grid", _write("i.inst", b"\0" * 2 * 4 * 4 * 4), "is too large",
         argv=lambda bad, tmp: ["render", "--labels", str(_npy("l.npy", np.zeros((4, 4, 2), np.uint8))(tmp)),
                                "--instances", str(bad), "--out", str(tmp / "r.png")], after=_nothing_written("r.png")),
    Case("cli-render-boxes-grid", _write("b.json", b'{"grid": [8, 8, 8], "instances": []}'),
         "its boxes are on a (8, 8, 8) grid",
         argv=lambda bad, tmp: ["render", "--labels", str(_npy("l.npy", np.zeros((4, 4, 2), np.uint8))(tmp)),
                                "--boxes", str(bad), "--out", str(tmp / "r.png")], after=_nothing_written("r.png")),
    Case("cli-render-boxes-not-instances-json", _write("b.json", b'{"grid": [4, 4, 2]}'),
         "expected the JSON of `voxdet-jax instances`",
         argv=lambda bad, tmp: ["render", "--labels", str(_npy("l.npy", np.zeros((4, 4, 2), np.uint8))(tmp)),
                                "--boxes", str(bad), "--out", str(tmp / "r.png")]),
    Case("cli-convert-official-config-objects", _npz("cfg.npz", meta_json=OBJECTS), "refused for safety",
         argv=lambda bad, tmp: ["convert", "--from-torch", str(bad), "--official-config", str(bad), "--out",
                                str(tmp / "c")]),  # fmt: skip
    Case("cli-convert-pickle", _evil_ckpt, "refuses for safety",
         argv=lambda bad, tmp: ["convert", "--from-torch", str(bad), "--preset", "tiny_synthetic", "--out",
                                str(tmp / "c")]),  # fmt: skip
    Case("cli-convert-unwritable-out", _unwritable, "is not writable",
         argv=lambda bad, tmp: ["convert", "--from-torch", str(_npz("sd.npz", a=np.zeros(2))(tmp)), "--preset",
                                "tiny_synthetic", "--out", str(bad)]),  # fmt: skip
    Case("cli-parity-reference-objects", _npz("ref.npz", **{"in/points": OBJECTS}), "refused for safety",
         argv=lambda bad, tmp: ["parity", "--ckpt", str(_workdir(tmp)), "--reference", str(bad)]),
    Case("cli-voxnt-objects", _npy("o.npy", OBJECTS), "refused for safety",
         argv=lambda bad, tmp: ["voxnt", "--labels", str(bad)]),
    Case("cli-voxnt-unwritable-out", _unwritable, "is not writable",
         argv=lambda bad, tmp: ["voxnt", "--grid", "32,32,16", "--out", str(bad / "o.npy")]),
    Case("cli-synth-unwritable-out", _unwritable, "is not writable",
         argv=lambda bad, tmp: ["synth", "--out", str(bad), "--no-progress"]),
    Case("cli-train-truncated-scan", lambda t: _sparse_scan(t, 20), "not a multiple of 16", never_reached=("train",),
         argv=lambda bad, tmp: _train_args(tmp / "tree", tmp), after=_nothing_written("w")),
    Case("cli-train-unwritable-workdir", _unwritable, "is not writable", never_reached=("train",),
         argv=lambda bad, tmp: ["train", "--workdir", str(bad)]),
    Case("cli-train-init-from-missing", lambda t: t / "no_pretraining_run", "no such work directory or checkpoint",
         never_reached=("train",),
         argv=lambda bad, tmp: ["train", "--preset", "tiny_camera_synthetic", "--set", f"train.init_from={bad}",
                                "--workdir", str(tmp / "w")], after=_nothing_written("w")),
    Case("cli-predict-depth-pretraining-run", _pretrain_workdir, "predicts no occupancy",
         argv=lambda bad, tmp: ["predict", "--ckpt", str(bad), "--out", str(tmp / "p")]),
    Case("cli-instances-missing-ckpt", lambda t: t / "no_run", "no such directory", never_reached=("frame_outputs",),
         argv=lambda bad, tmp: ["instances", "--ckpt", str(bad), "--out", str(tmp / "i")]),
    Case("cli-instances-depth-pretraining-run", _pretrain_workdir, "predicts no occupancy",
         never_reached=("frame_outputs",),
         argv=lambda bad, tmp: ["instances", "--ckpt", str(bad), "--out", str(tmp / "i")]),
    Case("cli-instances-unwritable-out", _unwritable, "is not writable", never_reached=("frame_outputs",),
         argv=lambda bad, tmp: ["instances", "--ckpt", str(_workdir(tmp)), "--out", str(bad)]),
    Case("cli-train-empty-scan-warns", lambda t: _sparse_scan(t, 0), "1 empty velodyne scan(s)", warning=True,
         call=lambda bad, tmp: _train_validate(_train_args(tmp / "tree", tmp))),
    Case("semantickitti-nonfinite-remission-refused", _nan_remission, "non-finite x, y, z or remission",
         call=lambda bad, tmp: sk.SemanticKittiLayout(tmp / "ds", grid_shape=G).load_points("08", 0, "error")),
    Case("checkpoint-flipped-bytes", _flipped_checkpoint, "is corrupt", call=lambda bad, tmp: _restore_tiny(tmp),
         error=ValueError),
]  # fmt: skip


# lazy module access keeps the table readable and the JAX imports out of the collection phase
def _kitti360():
    from voxdet_jax.data import kitti360

    return kitti360


def _k360(tmp: Path):
    from voxdet_jax.data.kitti360 import Kitti360Layout

    return Kitti360Layout(tmp / "k360", label_root=tmp / "labels", grid_shape=G)


def _cache_open(tmp: Path):
    from voxdet_jax.data.cache import LabelCache

    return LabelCache(tmp / "cache")


def _synthetic():
    from voxdet_jax.data import synthetic

    return synthetic


def _npfile():
    from voxdet_jax.data import npfile

    return npfile


def _pipeline():
    from voxdet_jax.data import pipeline

    return pipeline


def _lidar():
    from voxdet_jax.data import lidar

    return lidar


def _render():
    from voxdet_jax.data import render

    return render


def _timm():
    from voxdet_jax.porting import timm

    return timm


def _checkpoints():
    from voxdet_jax.porting import checkpoints

    return checkpoints


def _loop():
    from voxdet_jax.train import loop

    return loop


def _tiny_cfg(root: Path):
    """The previous release's model (16x16x8 labels) trained on ``root``: a 32x32x16 file grid."""
    import json

    from voxdet_jax.configs import ExperimentConfig

    d = json.loads((ASSET / "config.json").read_text())
    d["data"]["root"] = str(root)
    d["data"]["train_split"], d["data"]["val_split"] = "00", "08"
    return ExperimentConfig.from_dict(d)


def _truncated_train_label(tmp: Path) -> Path:
    _frame(tmp / "ds", "08", OLD_GRID)
    p = _frame(tmp / "ds", "00", OLD_GRID).voxel_path("00", 0, "label")
    p.write_bytes(p.read_bytes()[:100])
    return p


def _old_tree_at(tmp: Path, grid) -> Path:
    for s in sub.TEST_SEQUENCES:
        _frame(tmp / "ds", s, grid)
    return tmp / "ds" / "sequences" / "11" / "voxels"


def _sparse_scan(tmp: Path, size: int) -> Path:
    scan = _sparse_tree(tmp / "tree").velodyne_path("00", 0)
    scan.write_bytes(b"\0" * size)
    return scan


def _train_validate(argv: list[str]):
    from voxdet_jax.cli import build_parser
    from voxdet_jax.commands import train

    return train.validate(build_parser()[0].parse_args(argv))


# ---------------------------------------------------------------------------------------------------------------
# The sweep


def test_case_ids_are_unique_and_the_readme_counts_them():
    import re

    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids)) and all((c.call is None) != (c.argv is None) for c in CASES)
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    found = re.search(r"one table of (\d+) bad inputs: (\d+) for the\s+readers .*? and (\d+) for the commands", readme,
                      re.S)  # fmt: skip
    cli = sum(c.id.startswith("cli-") for c in CASES)
    assert found and tuple(map(int, found.groups())) == (len(CASES), len(CASES) - cli, cli)


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_bad_input(case: Case, tmp_path, capsys, monkeypatch):
    tmp_path = tmp_path.resolve()
    bad = case.make(tmp_path)
    named = case.names if case.names is not None else str(bad)
    for fn in case.never_reached:
        loop = _loop()

        def reached(*args, _fn=fn, **kwargs):
            raise AssertionError(f"voxdet_jax.train.loop.{_fn} was reached: the input is checked too late")

        monkeypatch.setattr(loop, fn, reached)
    if case.argv is not None:
        argv = case.argv(bad, tmp_path)
        capsys.readouterr()
        rc = main(argv)
        err = capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        errors = [ln for ln in lines if ln.startswith(f"voxdet-jax {argv[0]}: error: ")]
        assert rc == 2 and len(errors) == 1 and "Traceback" not in err, err
        assert case.expect in errors[0] and named in errors[0], errors[0]
    elif case.warning:
        capsys.readouterr()
        case.call(bad, tmp_path)
        warnings = [ln for ln in capsys.readouterr().err.splitlines() if ": warning: " in ln]
        assert len(warnings) == 1 and case.expect in warnings[0] and named in warnings[0], warnings
    else:
        with pytest.raises(case.error) as info:
            case.call(bad, tmp_path)
        msg = str(info.value.args[0]) if info.value.args else str(info.value)
        assert "\n" not in msg and case.expect in msg and named in msg, msg
    if case.after is not None:
        case.after(tmp_path)

"""Camera inputs of VoxDet-C: image / stereo-depth / calibration readers, the released image transform, colour
jitter, and the LiDAR-projected depth and semantic targets of the depth pretraining.

Spec: ``shared/spec/official_voxdet.md`` §2.1 (inputs), §2.8 (KITTI-360), §7 (augmentation, depth pretraining).
NumPy + PIL only (``voxdet_jax.data`` never imports JAX).

Files (``SemanticKittiLayout`` / ``Kitti360Layout`` give the paths)::

    SemanticKITTI  ROOT/sequences/SS/image_2/FFFFFF.png             left colour camera, uint8 RGB
                   ROOT/sequences/SS/calib.txt                      P2, Tr (velodyne -> cam0)
                   DEPTH/sequences/SS/FFFFFF.npy                    stereo depth, float32 (H0, W0) metres
    KITTI-360      ROOT/data_2d_raw/<drive>/image_00/data_rect/FFFFFF.png
                   DEPTH/sequences/<drive>/FFFFFF.npy
                   calibration hard-coded (voxdet_jax.data.kitti360.calib)

``DEPTH`` (the official ``stereo_depth_root``, MobileStereoNet maps) defaults to ``ROOT/depth``.

A raw camera frame (:func:`read_semantickitti_frame`, :func:`read_kitti360_frame`, or a synthetic generator) is a
dict ``image`` uint8 (H0, W0, 3), ``stereo_depth_raw`` float32 (H0, W0), ``P2`` / ``Tr`` float64 (4, 4);
:func:`camera_inputs` turns it into the transformed record (``img``, ``rots``, ``trans``, ``intrins``,
``post_rots``, ``post_trans``, ``bda``, ``stereo_depth``) and :func:`lidar_depth_targets` adds the sparse LiDAR
``gt_depths`` / ``gt_semantics``.

Official counterparts: ``LoadMultiViewImageFromFiles`` (mmdet3d_plugin/datasets/pipelines/loading_multiview_imgs.py)
with the SemanticKITTI / KITTI-360 dataset classes (mmdet3d_plugin/datasets/semantic_kitti.py, kitti360.py), and
``CreateDepthFromLiDAR(load_seg=True)`` (pipelines/lidar2depth.py). Hand-written here (no torch): the float32
camera-parameter arithmetic the official does in torch, and the colour jitter's random draws (torchvision's
``ColorJitter`` on a PIL image applies ``PIL.ImageEnhance`` Brightness / Contrast / Color, which is what this module
calls; only its random stream differs: a NumPy Generator instead of torch's).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageEnhance

from voxdet_jax.data import labels as _labels
from voxdet_jax.data.npfile import load_npy

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "INPUT_SIZE_KITTI360",
    "INPUT_SIZE_SEMANTICKITTI",
    "ImageAugmentation",
    "apply_color_jitter",
    "camera_inputs",
    "camera_parameters",
    "check_input_size",
    "frame_label",
    "lidar_depth_targets",
    "normalize_image",
    "point_labels_to_learning",
    "read_image",
    "read_kitti360_frame",
    "read_semantickitti_frame",
    "read_stereo_depth",
    "sample_augmentation",
    "sample_color_jitter",
    "transform_depth",
    "transform_image",
]

INPUT_SIZE_SEMANTICKITTI: tuple[int, int] = (384, 1280)
"""(fH, fW) of the released SemanticKITTI camera config (``data_config['input_size']``)."""
INPUT_SIZE_KITTI360: tuple[int, int] = (384, 1408)
"""(fH, fW) of the released KITTI-360 camera config (§2.8)."""
IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)

COLOR_JITTER: tuple[float, float, float] = (0.4, 0.4, 0.4)
"""The released ``ColorJitter(brightness, contrast, saturation)`` strengths (train only)."""

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"  # the IEND chunk: length 0, type, CRC

_ENHANCERS = (ImageEnhance.Brightness, ImageEnhance.Contrast, ImageEnhance.Color)
"""torchvision's ColorJitter op ids 0, 1, 2 on a PIL image (op 3, hue, is off in the released configs)."""


# ----------------------------------------------------------------------------------------------------------------
# The released resize / crop rule


@dataclasses.dataclass(frozen=True)
class ImageAugmentation:
    """The resize and crop of ``LoadMultiViewImageFromFiles.sample_augmentation`` for one frame.

    Attributes:
      resize: the factor ``fW / W0`` (Python float, as the official computes it).
      resize_dims: ``(newW, newH) = (int(W0 * resize), int(H0 * resize))`` (PIL size order).
      crop: PIL crop box ``(crop_w, crop_h, crop_w + fW, crop_h + fH)``; parts outside the resized image are black
        (``crop_h < 0`` pads rows at the top, ``newW < fW`` leaves black columns on the right).
    """

    resize: float
    resize_dims: tuple[int, int]
    crop: tuple[int, int, int, int]


def check_input_size(input_size: Sequence[int]) -> tuple[int, int]:
    """``(H, W)`` as two positive ints, or ``ValueError`` naming ``input_size``."""
    try:
        fh, fw = (int(v) for v in input_size)
    except (TypeError, ValueError):
        raise ValueError(f"input_size: expected (H, W), two positive ints, got {input_size!r}") from None
    if fh <= 0 or fw <= 0:
        raise ValueError(f"input_size: expected (H, W), two positive ints, got {input_size!r}")
    return fh, fw


def sample_augmentation(height: int, width: int, input_size: Sequence[int], *, train: bool) -> ImageAugmentation:
    """Resize factor, resized size and crop box of an ``height x width`` image (spec §2.1, §2.8).

    The released rule with its config ranges at 0 (``resize=(0,0)``, ``crop_h=(0,0)``, ``resize_test=0``, no flip
    or rotation): ``resize = float(fW) / float(W)``, ``resize_dims = (int(W * resize), int(H * resize))``,
    ``crop_h = int((1 - 0) * newH) - fH``; ``crop_w = int(uniform(0, max(0, newW - fW)))`` in training and
    ``int(max(0, newW - fW) / 2)`` in test. ``newW <= fW`` always holds for this resize (``int(W * fW / W)`` is
    ``fW`` or, by float rounding, ``fW - 1``: 1241 -> 1279 at 1280 wide), so both give ``crop_w = 0`` and
    ``train`` changes nothing here; it is kept for the official signature.
    """
    fh, fw = check_input_size(input_size)
    height, width = int(height), int(width)
    if height <= 0 or width <= 0:
        raise ValueError(f"image size: expected positive height and width, got {height}x{width}")
    resize = float(fw) / float(width)
    new_w, new_h = int(width * resize), int(height * resize)
    crop_h = int((1 - 0.0) * new_h) - fh
    # train: int(np.random.uniform(0, max(0, newW - fW))) is int(uniform(0, 0)) = 0; test: int(0 / 2) = 0
    crop_w = 0 if train else int(max(0, new_w - fw) / 2)
    return ImageAugmentation(resize, (new_w, new_h), (crop_w, crop_h, crop_w + fw, crop_h + fh))


def transform_image(image: np.ndarray | Image.Image, aug: ImageAugmentation) -> Image.Image:
    """``img.resize(resize_dims)`` (PIL bicubic, the default for RGB) then ``img.crop(crop)`` -> PIL RGB image."""
    img = image if isinstance(image, Image.Image) else Image.fromarray(_check_image(image), "RGB")
    return img.resize(aug.resize_dims, Image.Resampling.BICUBIC).crop(aug.crop)


def transform_depth(depth: np.ndarray, aug: ImageAugmentation) -> np.ndarray:
    """The stereo depth through the image's resize and crop: ``Image.fromarray(depth)`` (mode ``'F'``), bicubic
    resize, crop (outside -> 0) -> float32 ``(fH, fW)`` metres (official ``ToTensor`` of a mode-F image)."""
    img = Image.fromarray(np.ascontiguousarray(depth, np.float32), "F")
    return np.asarray(img.resize(aug.resize_dims, Image.Resampling.BICUBIC).crop(aug.crop), np.float32)


def camera_parameters(P2: np.ndarray, Tr: np.ndarray, aug: ImageAugmentation) -> dict[str, np.ndarray]:
    """The camera-parameter tuple ``img_inputs[1:7]`` of one camera (N = 1), float32 as the official torch code.

    Returns ``rots (1, 3, 3)``, ``trans (1, 3)`` (blocks of ``cam2lidar = inverse(Tr)``, inverted in float32 like
    ``torch.Tensor(lidar2cam).inverse()``), ``intrins (1, 4, 4)`` (``P2``), ``post_rots (1, 3, 3)`` =
    ``diag(r, r, 1)``, ``post_trans (1, 3)`` = ``(-crop_w, -crop_h, 0)``, ``bda (4, 4)`` = identity
    (``apply_bda=False``). (With no rotation or flip the official ``A @ post_rot`` and ``A @ (-b) + b`` steps are
    exact identities and are left out.)
    """
    P2 = _mat44(P2, "P2")
    Tr = _mat44(Tr, "Tr")
    cam2lidar = np.linalg.inv(Tr.astype(np.float32)).astype(np.float32)
    post_rot = np.eye(3, dtype=np.float32)
    post_rot[:2, :2] *= np.float32(aug.resize)
    post_tran = np.zeros(3, np.float32)
    post_tran[:2] -= np.asarray(aug.crop[:2], np.float32)  # 0 - crop (so +0.0, not -0.0, as torch's post_tran -= crop)
    return {
        "rots": cam2lidar[None, :3, :3].copy(),
        "trans": cam2lidar[None, :3, 3].copy(),
        "intrins": P2.astype(np.float32)[None],
        "post_rots": post_rot[None],
        "post_trans": post_tran[None],
        "bda": np.eye(4, dtype=np.float32),
    }


# ----------------------------------------------------------------------------------------------------------------
# Colour jitter and normalisation


def sample_color_jitter(
    rng: np.random.Generator, strength: Sequence[float] = COLOR_JITTER
) -> tuple[tuple[int, ...], tuple[float | None, ...]]:
    """Draw one ``ColorJitter(brightness, contrast, saturation)``: ``(order, factors)``.

    ``order`` is a random permutation of the op ids ``0, 1, 2`` (brightness, contrast, saturation; torchvision
    draws ``randperm(4)`` with hue, op 3, off), ``factors[i]`` uniform in ``[max(0, 1 - s_i), 1 + s_i]`` (None
    where ``s_i = 0``: torchvision skips that op). Seeded by ``rng`` (reproducible; not torch's random stream).
    """
    s = tuple(float(v) for v in strength)
    if len(s) != 3 or min(s) < 0:
        raise ValueError(
            f"color_jitter: expected 3 non-negative strengths (brightness, contrast, saturation), got {strength!r}"
        )
    order = tuple(int(i) for i in rng.permutation(3))
    factors = tuple(float(rng.uniform(max(0.0, 1.0 - v), 1.0 + v)) if v > 0 else None for v in s)
    return order, factors


def apply_color_jitter(img: Image.Image, order: Sequence[int], factors: Sequence[float | None]) -> Image.Image:
    """Apply the drawn jitter to a PIL RGB image in ``order`` (``PIL.ImageEnhance``, as torchvision's PIL path)."""
    for i in order:
        if factors[i] is not None:
            img = _ENHANCERS[i](img).enhance(factors[i])
    return img


def normalize_image(img: Image.Image | np.ndarray) -> np.ndarray:
    """``ToTensor`` + ``Normalize(IMAGENET_MEAN, IMAGENET_STD)`` channel-last: float32 ``(H, W, 3)``
    ``(x / 255 - mean) / std``, in float32 as torch does."""
    x = np.asarray(img, np.uint8).astype(np.float32) / np.float32(255)
    return (x - np.asarray(IMAGENET_MEAN, np.float32)) / np.asarray(IMAGENET_STD, np.float32)


# ----------------------------------------------------------------------------------------------------------------
# The whole transform


def camera_inputs(
    image: np.ndarray,
    stereo_depth_raw: np.ndarray,
    P2: np.ndarray,
    Tr: np.ndarray,
    input_size: Sequence[int],
    *,
    train: bool,
    jitter_rng: np.random.Generator | None = None,
    color_jitter: Sequence[float] | None = COLOR_JITTER,
) -> dict[str, np.ndarray]:
    """A raw camera frame -> the transformed camera record (``LoadMultiViewImageFromFiles``, spec §2.1 / §2.8).

    Args:
      image: uint8 ``(H0, W0, 3)`` RGB.
      stereo_depth_raw: ``(H0, W0)`` metres (0 = no depth), any float dtype (read as float32).
      P2: ``(4, 4)`` (or ``(3, 4)``) left-camera projection; Tr: ``(4, 4)`` (or ``(3, 4)``) velodyne -> cam0.
      input_size: ``(fH, fW)`` the network sees (released ``(384, 1280)``; KITTI-360 ``(384, 1408)``; small
        presets e.g. ``(96, 320)`` with the same rule).
      train: training mode (the colour jitter runs only then).
      jitter_rng: the Generator the jitter is drawn from (required when ``train`` and ``color_jitter``).
      color_jitter: ``(brightness, contrast, saturation)`` strengths, or None for no jitter.

    Returns:
      ``img`` float32 ``(fH, fW, 3)`` ImageNet-normalised; ``rots (1, 3, 3)``, ``trans (1, 3)``, ``intrins (1, 4,
      4)``, ``post_rots (1, 3, 3)``, ``post_trans (1, 3)``, ``bda (4, 4)`` float32 (:func:`camera_parameters`);
      ``stereo_depth`` float32 ``(fH, fW)`` metres.

    Order as the official: resize, crop, (train) ColorJitter on the PIL image, then ToTensor + Normalize; the
    depth map gets the same resize and crop (no jitter).
    """
    image = _check_image(image)
    depth = np.asarray(stereo_depth_raw)
    if depth.shape != image.shape[:2]:
        raise ValueError(f"stereo_depth_raw: expected the image's shape {image.shape[:2]} (H0, W0), got {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"stereo_depth_raw: expected a float array (metres), got dtype {depth.dtype}")
    aug = sample_augmentation(image.shape[0], image.shape[1], input_size, train=train)
    out = camera_parameters(P2, Tr, aug)
    img = transform_image(image, aug)
    if train and color_jitter is not None:
        if jitter_rng is None:
            raise ValueError("jitter_rng: a numpy Generator is required for the training colour jitter")
        img = apply_color_jitter(img, *sample_color_jitter(jitter_rng, color_jitter))
    out["img"] = normalize_image(img)
    out["stereo_depth"] = transform_depth(depth, aug)
    return out


# ----------------------------------------------------------------------------------------------------------------
# LiDAR-projected depth-pretraining targets


def point_labels_to_learning(
    raw: np.ndarray, labelset: _labels.LabelSet | str = _labels.SEMANTIC_KITTI, *, source: str | None = None
) -> np.ndarray:
    """Per-point raw semantic ids (``labels/*.label & 0xFFFF``) -> uint8 learning ids with the yaml
    ``learning_map`` **as is** (``CreateDepthFromLiDAR``'s ``np.vectorize(learning_map.__getitem__)``): raw 1, 52,
    99 map to 0 (not to 255 as in the completion LUT of :func:`voxdet_jax.data.labels.remap_raw_to_learning`).
    A raw id missing from the map (the official raises ``KeyError``) raises ``ValueError`` naming ``source``."""
    ls = _labels.get_labelset(labelset)
    raw = np.asarray(raw).astype(np.int64)
    size = max(ls.learning_map) + 1
    lut = np.full(size, -1, np.int64)
    for r, lid in ls.learning_map.items():
        lut[r] = lid
    inside = (raw >= 0) & (raw < size)
    out = np.full(raw.shape, -1, np.int64)
    out[inside] = lut[raw[inside]]
    if (out < 0).any():
        bad = np.unique(raw[out < 0])[:10].tolist()
        where = f"point label file {source!r}" if source else "point_labels"
        raise ValueError(f"{where}: raw ids {bad} are not in the {ls.name} learning_map")
    return out.astype(np.uint8)


def lidar_depth_targets(
    points: np.ndarray,
    point_labels: np.ndarray | None,
    rots: np.ndarray,
    trans: np.ndarray,
    intrins: np.ndarray,
    post_rots: np.ndarray,
    post_trans: np.ndarray,
    image_size: Sequence[int],
) -> tuple[np.ndarray, np.ndarray]:
    """Sparse LiDAR depth and semantics at the transformed image's pixels (``CreateDepthFromLiDAR``, spec §7).

    Args:
      points: ``(N, 3+)`` float velodyne points (x, y, z used).
      point_labels: ``(N,)`` uint8 learning ids (:func:`point_labels_to_learning`), or None.
      rots, trans, intrins, post_rots, post_trans: one camera's parameters as :func:`camera_parameters` gives them
        (leading camera axis of 1 optional).
      image_size: ``(H, W)`` of the transformed image.

    Returns:
      ``gt_depths`` float32 ``(H, W)`` (camera z in metres, 0 = no point) and ``gt_semantics`` uint8 ``(H, W)``
      (the point's learning id, 255 = no point; all 255 without ``point_labels``).

    The official arithmetic in float32: ``p_cam = inverse(rots) @ (p - trans)``, ``(u, v, d) = intrins @ [p_cam,
    1]``, ``(u, v) /= d``, then ``post_rots[:2, :2] @ (u, v) + post_trans[:2]``; a point counts when ``0 <= u <=
    W - 1``, ``0 <= v <= H - 1`` and ``d > 0`` (behind the camera and outside the image are dropped) and lands on
    pixel ``(round(v), round(u))`` (half to even, as ``torch.round``). Several points on one pixel: the official
    sorts by depth descending and scatters, so the **nearest** point wins; here that is made explicit (ties in
    depth: the first such point of ``points``). The official leaves pixels without a point at 0 in both maps and
    masks the seg loss by ``gt_depths > 0``; here they are 255 in ``gt_semantics`` (same pixels counted).
    """
    h, w = check_input_size(image_size)
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points: expected shape (N, 3) or (N, 4), got {pts.shape}")
    xyz = pts[:, :3].astype(np.float32)
    if point_labels is not None:
        point_labels = np.asarray(point_labels).reshape(-1)
        if point_labels.shape[0] != xyz.shape[0]:
            raise ValueError(f"point_labels: expected {xyz.shape[0]} labels (one per point), got {point_labels.shape}")
    rot = np.asarray(rots, np.float32).reshape(3, 3)
    tran = np.asarray(trans, np.float32).reshape(3)
    intrin = np.asarray(intrins, np.float32).reshape(4, 4)
    post_rot = np.asarray(post_rots, np.float32).reshape(3, 3)
    post_tran = np.asarray(post_trans, np.float32).reshape(3)

    cam = (xyz - tran) @ np.linalg.inv(rot).astype(np.float32).T
    hom = np.concatenate([cam, np.ones((len(cam), 1), np.float32)], axis=1) @ intrin.T
    d = hom[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = hom[:, :2] / d[:, None]
    uv = uv @ post_rot[:2, :2].T + post_tran[:2]
    u, v = uv[:, 0], uv[:, 1]
    valid = (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1) & (d > 0)
    idx = np.flatnonzero(valid)
    rows = np.round(v[idx]).astype(np.int64)
    cols = np.round(u[idx]).astype(np.int64)
    pix = rows * w + cols
    order = np.lexsort((idx, d[idx], pix))  # by pixel, then nearest first, then input order
    pix, first = pix[order], idx[order]
    keep = np.ones(len(pix), bool)
    keep[1:] = pix[1:] != pix[:-1]
    pix, first = pix[keep], first[keep]

    gt_depths = np.zeros(h * w, np.float32)
    gt_depths[pix] = d[first]
    gt_semantics = np.full(h * w, _labels.IGNORE, np.uint8)
    if point_labels is not None:
        gt_semantics[pix] = point_labels[first].astype(np.uint8)
    return gt_depths.reshape(h, w), gt_semantics.reshape(h, w)


# ----------------------------------------------------------------------------------------------------------------
# Readers


def frame_label(sequence: str, frame: str | int) -> str:
    """``"08/000005"``: how errors name a frame."""
    return f"{sequence}/{int(frame):06d}"


def read_image(path: str | os.PathLike, *, frame: str | None = None) -> np.ndarray:
    """A camera PNG -> uint8 ``(H0, W0, 3)`` RGB (``Image.open(path).convert('RGB')``).

    The whole file is decoded here (PIL opens lazily), so a truncated or undecodable file raises ``ValueError``
    naming it (and ``frame``); a missing one ``FileNotFoundError``. A PNG must also end with its ``IEND`` chunk:
    PIL decodes a PNG cut after (or in the last bytes of) its image data without complaint.
    """
    path = Path(path)
    what = f" (frame {frame})" if frame else ""
    if not path.is_file():
        raise FileNotFoundError(f"camera image file {str(path)!r}{what} not found")
    with open(path, "rb") as f:
        head = f.read(len(_PNG_SIGNATURE))
        f.seek(max(0, path.stat().st_size - len(_PNG_END)))
        tail = f.read()
    if head == _PNG_SIGNATURE and tail != _PNG_END:
        raise ValueError(
            f"camera image file {str(path)!r}{what} is truncated or not a readable image: no PNG end chunk"
        )
    try:
        with Image.open(path) as im:
            im.load()
            arr = np.asarray(im.convert("RGB"), np.uint8)
    except Exception as err:  # PIL raises OSError, SyntaxError, ValueError, struct.error, ... for bad files
        text = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(
            f"camera image file {str(path)!r}{what} is truncated or not a readable image: {text}"
        ) from None
    return arr


def read_stereo_depth(
    path: str | os.PathLike, image_shape: Sequence[int] | None = None, *, frame: str | None = None
) -> np.ndarray:
    """A stereo depth ``.npy`` (MobileStereoNet map, metres) -> float32 ``(H0, W0)``.

    ``image_shape`` ``(H0, W0)``: the frame's image size, which the map must have (``ValueError`` naming the file,
    the frame and both shapes). A missing file raises ``FileNotFoundError``; an unreadable one ``ValueError``
    (:func:`voxdet_jax.data.npfile.load_npy`).
    """
    path = Path(path)
    what = f" (frame {frame})" if frame else ""
    if not path.is_file():
        raise FileNotFoundError(f"stereo depth file {str(path)!r}{what} not found")
    arr = load_npy(path, "stereo depth")
    if arr.ndim != 2 or (image_shape is not None and arr.shape != tuple(int(s) for s in image_shape)[:2]):
        exp = f"the image's (H0, W0) = {tuple(image_shape)[:2]}" if image_shape is not None else "(H0, W0)"
        raise ValueError(f"stereo depth file {str(path)!r}{what}: expected shape {exp}, got {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"stereo depth file {str(path)!r}{what}: expected a float array (metres), got {arr.dtype}")
    return arr.astype(np.float32, copy=False)


def _read_frame_files(image: Path, depth: Path, frame: str) -> dict[str, np.ndarray]:
    img = read_image(image, frame=frame)
    return {"image": img, "stereo_depth_raw": read_stereo_depth(depth, img.shape[:2], frame=frame)}


def read_semantickitti_frame(
    layout, seq: str | int, frame: str | int, *, stereo_depth_root: str | os.PathLike | None = None,
    calib: Mapping[str, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:  # fmt: skip
    """The raw camera frame of SemanticKITTI ``seq/frame``: ``image``, ``stereo_depth_raw``, ``P2``, ``Tr``.

    Args:
      layout: a :class:`voxdet_jax.data.semantickitti.SemanticKittiLayout`.
      stereo_depth_root: the folder holding ``sequences/SS/FFFFFF.npy`` (default ``layout.root / "depth"``).
      calib: the sequence's :func:`~voxdet_jax.data.semantickitti.read_calib` result, when already read (sources
        read ``calib.txt`` once per sequence); else it is read here (a file without P2 / Tr: ``ValueError`` naming
        it).
    """
    name = frame_label(layout.sequence_dir(seq).name, frame)
    cal = layout.load_calib(seq) if calib is None else calib
    out = _read_frame_files(
        layout.image_path(seq, frame), layout.stereo_depth_path(seq, frame, stereo_depth_root), name
    )
    out.update(P2=np.asarray(cal["P2"], np.float64), Tr=np.asarray(cal["Tr"], np.float64))
    return out


def read_kitti360_frame(
    layout, drive: str | int, frame: str | int, *, stereo_depth_root: str | os.PathLike | None = None
) -> dict[str, np.ndarray]:
    """The raw camera frame of KITTI-360 ``drive/frame`` (``image_00/data_rect``, hard-coded calibration with
    ``Tr = [inv(cam2velo)[:3, :4]; 0 0 0 1]`` as the official ``read_calib``); see :func:`read_semantickitti_frame`."""
    from voxdet_jax.data import kitti360

    name = frame_label(kitti360.drive_name(drive), frame)
    cal = kitti360.calib()
    tr = np.eye(4)
    tr[:3, :4] = cal["Tr"][:3, :4]
    out = _read_frame_files(
        layout.image_path(drive, frame), layout.stereo_depth_path(drive, frame, stereo_depth_root), name
    )
    out.update(P2=cal["P2"], Tr=tr)
    return out


# ----------------------------------------------------------------------------------------------------------------
# Checks


def _check_image(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or min(image.shape[:2]) == 0:
        raise ValueError(f"image: expected uint8 (H0, W0, 3) RGB, got {image.dtype} {image.shape}")
    return np.ascontiguousarray(image)


def _mat44(m: np.ndarray, name: str) -> np.ndarray:
    m = np.asarray(m, np.float64)
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise ValueError(f"{name}: expected a finite (4, 4) or (3, 4) matrix, got shape {m.shape}")
    return m

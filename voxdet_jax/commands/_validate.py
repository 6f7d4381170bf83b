"""Checks the subcommands run before any heavy import (no JAX, Flax, orbax or grain: stat calls and small reads).

Each raises ``FileNotFoundError`` / ``NotADirectoryError`` / ``ValueError`` with a one-line message that starts
with the argument it is about; :func:`warn` prints the project's one-line warnings (``voxdet-jax CMD: warning:``).
"""

from __future__ import annotations

import sys
from pathlib import Path

__all__ = ["check_dataset", "check_input_file", "check_output_dir", "check_run_data", "warn"]


def warn(command: str, message: str) -> None:
    print(f"voxdet-jax {command}: warning: {message}", file=sys.stderr)


def check_input_file(path: str, arg: str) -> Path:
    """``path`` as a ``Path`` when it is an existing file; one-line errors naming ``arg`` otherwise."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{arg}: {str(p)!r} not found (no such file)")
    if not p.is_file():
        raise IsADirectoryError(f"{arg}: expected a file, got the directory {str(p)!r}")
    return p


def check_output_dir(path: str, arg: str) -> Path:
    """An output folder may be missing (it is created) or a directory, never a file, and must be writable
    (:func:`voxdet_jax.io_utils.check_writable_dir`: a probe file in it, or in its nearest existing parent)."""
    from voxdet_jax.io_utils import check_writable_dir

    p = Path(path)
    if p.exists() and not p.is_dir():
        raise NotADirectoryError(f"{arg} {str(p)!r}: expected a directory, got a file")
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise NotADirectoryError(f"{arg} {str(p)!r}: {str(parent)!r} is a file, not a directory")
            break
    return check_writable_dir(p, arg)


def check_dataset(
    root: str,
    splits: dict[str, str],
    grid,
    command: str,
    arg: str = "--data",
    *,
    labels: bool = True,
    camera: bool = False,
    stereo_depth_root: str | None = None,
) -> dict[str, int]:
    """Check a SemanticKITTI-layout tree for the given splits (``{"train": "train", "val": "08"}``) by stat only.

    Errors (one line, naming ``arg``): the folder or its ``sequences/`` is missing, a split has no sequence or no
    frame, a frame's ``voxels/NNNNNN.label`` or ``voxels/NNNNNN.invalid`` (only with ``labels``: ``predict``
    reads none) or ``velodyne/NNNNNN.bin`` is missing or has the wrong size
    (:meth:`~voxdet_jax.data.semantickitti.SemanticKittiLayout.check_frames`). Warnings (:func:`warn`, the count
    and the first file): empty velodyne scans (they train on no points) and ``voxels/NNNNNN.bin`` files of the
    wrong size (input occupancy: the LiDAR model does not read them, but they list the frames). With ``camera``
    the velodyne scans are not needed; each frame's ``image_2/NNNNNN.png`` and stereo depth
    ``STEREO_DEPTH_ROOT/sequences/SS/NNNNNN.npy`` (default ``ROOT/depth``) must exist instead. Returns the frame
    count per split.
    """
    from voxdet_jax.data.semantickitti import SemanticKittiLayout

    r = Path(root)
    if not r.is_dir():
        what = "a file, expected a directory" if r.exists() else "no such directory"
        raise FileNotFoundError(f"{arg} {root!r}: {what} (a SemanticKITTI-layout root holding sequences/)")
    if not (r / "sequences").is_dir():
        raise FileNotFoundError(f"{arg} {root!r}: no sequences/ folder (expected ROOT/sequences/SS/voxels/...)")
    x, y, z = grid
    layout = SemanticKittiLayout(r, grid_shape=grid)
    counts = {}
    empty_scans: list[Path] = []
    bad_bits: list[Path] = []
    for name, split in splits.items():
        spec = [s.strip() for s in split.split(",")] if "," in split else split
        try:
            frames = layout.frame_list(spec)
        except (FileNotFoundError, ValueError) as err:
            raise FileNotFoundError(f"{arg} {root!r}: {name} split {split!r}: {err}") from None
        if not frames:
            raise FileNotFoundError(f"{arg} {root!r}: {name} split {split!r} has no frame (no voxels/NNNNNN.bin)")
        try:
            found = layout.check_frames(frames, labels=labels, points=not camera)
        except (FileNotFoundError, ValueError) as err:
            raise type(err)(f"{arg} {root!r}: {err}") from None
        if camera:
            for seq, frame in frames:
                for what, path in (("image", layout.image_path(seq, frame)),
                                   ("stereo depth", layout.stereo_depth_path(seq, frame, stereo_depth_root))):  # fmt: skip
                    if not path.is_file():
                        raise FileNotFoundError(f"{arg} {root!r}: frame {seq}/{frame}: {what} {str(path)!r} missing")
        empty_scans += found["empty_scans"]
        bad_bits += found["bad_occupancy"]
        counts[name] = len(frames)
    if empty_scans:
        warn(command, f"{len(empty_scans)} empty velodyne scan(s) (0 points; those frames train on no input), "
                      f"first {str(empty_scans[0])!r}")  # fmt: skip
    if bad_bits:
        warn(command, f"{len(bad_bits)} voxels/*.bin file(s) not {x * y * z // 8} bytes (truncated input occupancy; "
                      f"the LiDAR model does not read it, so training goes on), first {str(bad_bits[0])!r}")  # fmt: skip
    return counts


def check_run_data(exp, data: str | None, splits: dict[str, str], command: str, *, labels: bool = True) -> None:
    """:func:`check_dataset` of ``data`` (the ``--data`` flag) or else the experiment's ``data.root``, at the file
    grid (the model's label grid times ``data.label_downsample``); nothing to check for synthetic data. Without
    ``labels`` the ground-truth files are not required (``predict``). A camera model (``model.kind`` ``voxdet_c``)
    needs images and stereo depth instead of velodyne scans. A KITTI-360 tree (``data.dataset``) is checked by its
    source when the run builds it."""
    root = data if data is not None else exp.data.root
    if root is None or exp.data.dataset != "semantickitti":
        return
    grid = tuple(s * exp.data.label_downsample for s in exp.model.label_shape)
    camera = getattr(type(exp.model), "kind", None) in ("voxdet_c", "cgformer_seg_depth")
    check_dataset(root, splits, grid, command, "--data" if data is not None else "data.root", labels=labels,
                  camera=camera, stereo_depth_root=exp.data.stereo_depth_root)  # fmt: skip

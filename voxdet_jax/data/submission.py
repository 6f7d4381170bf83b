"""SemanticKITTI SSC predictions and the CodaLab submission zip (``semantickitti_format.md`` §1.8, §2).

* A prediction is ``PRED/sequences/SS/predictions/NNNNNN.label``: 2,097,152 **uint16 raw ids** (learning ids
  0..19 passed through ``learning_map_inv``), C order ``[x, y, z]`` - the same format as a ground-truth
  ``voxels/*.label``. Writing learning ids without the inverse map makes the official evaluator crash (train
  id 1 read as raw 1 = outlier maps to 255), so :func:`write_prediction` always maps, and refuses 255.
* The zip (``validate_submission.py --task completion``) must hold the directory entries ``sequences/``,
  ``sequences/SS/`` and ``sequences/SS/predictions/`` for SS = 11..21, exactly one label file per
  ``voxels/*.bin`` of those sequences (name ``os.path.splitext(name)[0] + ".label"``) with 2 bytes per voxel of
  the unpacked ``.bin``, nothing else except an optional top-level ``description.txt``. The validator derives the
  needed names from *every* entry of ``voxels/``, so a test sequence holding anything besides ``*.bin`` (ground
  truth ``.label``/``.invalid``/``.occluded``) makes it reject every zip ("unneeded predictions").
  :func:`validate_submission_zip` re-implements those checks step by step (and raises one ``ValueError``
  listing the first problems) so a zip can be checked before uploading; :func:`check_submission_dataset` says
  up front when no zip can pass.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from voxdet_jax.data import labels as _labels
from voxdet_jax.data.semantickitti import (
    GRID_SHAPE,
    SPLITS,
    frame_name,
    read_label,
    remap_label_file,
    sequence_name,
    write_label,
)

TEST_SEQUENCES: tuple[str, ...] = SPLITS["test"]


def prediction_path(pred_root: str | os.PathLike, sequence: int | str, frame: int | str) -> Path:
    """``PRED/sequences/SS/predictions/NNNNNN.label``."""
    return Path(pred_root) / "sequences" / sequence_name(sequence) / "predictions" / f"{frame_name(frame)}.label"


def write_prediction(
    pred_root: str | os.PathLike,
    sequence: int | str,
    frame: int | str,
    prediction: np.ndarray,
    labelset: _labels.LabelSet | str = _labels.SEMANTIC_KITTI,
    *,
    grid_shape: Sequence[int] = GRID_SHAPE,
) -> Path:
    """Write learning-id predictions as an official raw-id ``.label`` (atomic).

    Args:
      pred_root: output root (the folder that will hold ``sequences/``).
      sequence, frame: e.g. ``"11"``, ``"000005"`` (ints accepted).
      prediction: integer ``grid_shape`` (default ``(256, 256, 32)``) learning ids ``0..C-1`` (argmax output).
      labelset: class table for the inverse map.

    Returns the written path. Official counterpart: VoxDet ``--save_path ... --test_mapping``
    (``inv_map[pred].astype(np.uint16)``).
    """
    prediction = np.asarray(prediction)
    if prediction.shape != tuple(grid_shape):
        raise ValueError(f"prediction: expected shape {tuple(grid_shape)}, got {prediction.shape}")
    raw = _labels.learning_to_raw(prediction, labelset)
    return write_label(prediction_path(pred_root, sequence, frame), raw)


def read_prediction(
    path: str | os.PathLike,
    labelset: _labels.LabelSet | str | None = _labels.SEMANTIC_KITTI,
    *,
    grid_shape: Sequence[int] = GRID_SHAPE,
) -> np.ndarray:
    """Read a prediction ``.label``: uint8 learning ids (through the remap LUT) or, with ``labelset=None``,
    the uint16 raw ids as stored. Shape ``grid_shape``. Raw ids ``>= 359`` raise ``ValueError`` naming the file."""
    raw = read_label(path, grid_shape)
    if labelset is None:
        return raw
    return remap_label_file(raw, labelset, path)


def _expected_members(dataset_root: Path, sequences: Iterable[str]) -> tuple[dict[str, int], list[str]]:
    """``{zip member name: expected byte size}`` for every voxels/*.bin of ``sequences``; also missing dirs."""
    expected: dict[str, int] = {}
    missing_dirs = []
    for s in sequences:
        vdir = dataset_root / "sequences" / s / "voxels"
        if not vdir.is_dir():
            missing_dirs.append(str(vdir))
            continue
        for p in sorted(vdir.glob("*.bin")):
            # unpacked voxel count of the .bin (8 per byte) * 2 bytes per uint16 label
            expected[f"sequences/{s}/predictions/{p.stem}.label"] = p.stat().st_size * 8 * 2
    return expected, missing_dirs


def make_submission_zip(
    pred_root: str | os.PathLike,
    zip_path: str | os.PathLike,
    *,
    dataset_root: str | os.PathLike | None = None,
    sequences: Sequence[int | str] = TEST_SEQUENCES,
    description: dict[str, str] | str | None = None,
) -> Path:
    """Zip ``PRED/sequences/SS/predictions/*.label`` into a CodaLab completion submission (atomic).

    Args:
      pred_root: folder holding ``sequences/SS/predictions/``.
      zip_path: output path; must end in ``.zip`` (the validator checks it).
      dataset_root: the SemanticKITTI root holding ``sequences/SS/voxels/*.bin``. When given, the zip holds
        exactly the predictions the validator requires, and a missing or wrong-size one, or a test sequence's
        voxels folder the validator cannot accept any zip for (:func:`check_submission_dataset`), raises
        ``ValueError`` before anything is written; without it every ``*.label`` under the predictions folders is zipped.
      sequences: sequences to include (default the test split 11..21).
      description: optional top-level ``description.txt``: a string, or a dict such as
        ``{"name": ..., "pdf url": ..., "code url": ...}`` written as ``key: value`` lines.

    Returns the zip path. The archive is written with ZIP_DEFLATED to a temp file and renamed into place.
    """
    pred_root, zip_path = Path(pred_root), Path(zip_path)
    if zip_path.suffix != ".zip":
        raise ValueError(f"zip_path: must end with '.zip' (the official validator requires it), got {zip_path}")
    seqs = [sequence_name(s) for s in sequences]
    members: list[tuple[str, Path]] = []
    if dataset_root is not None:
        check_submission_dataset(dataset_root, [s for s in seqs if s in TEST_SEQUENCES])
        expected, missing_dirs = _expected_members(Path(dataset_root), seqs)
        problems = []
        for name, size in expected.items():
            src = pred_root / name
            if not src.is_file():
                problems.append(f"missing prediction {str(src)!r}")
            elif src.stat().st_size != size:
                problems.append(f"{str(src)!r}: expected {size} bytes, found {src.stat().st_size}")
            else:
                members.append((name, src))
        if problems:
            more = f" (and {len(problems) - 10} more)" if len(problems) > 10 else ""
            raise ValueError("cannot build submission: " + "; ".join(problems[:10]) + more)
    else:
        for s in seqs:
            pdir = pred_root / "sequences" / s / "predictions"
            if not pdir.is_dir():
                raise FileNotFoundError(f"prediction folder {str(pdir)!r} not found")
            members += [(f"sequences/{s}/predictions/{p.name}", p) for p in sorted(pdir.glob("*.label"))]

    zip_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{zip_path.name}.", suffix=".tmp", dir=zip_path.parent)
    os.close(fd)
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            zf.writestr(zipfile.ZipInfo("sequences/"), b"")
            for s in seqs:
                zf.writestr(zipfile.ZipInfo(f"sequences/{s}/"), b"")
                zf.writestr(zipfile.ZipInfo(f"sequences/{s}/predictions/"), b"")
            for name, src in members:
                zf.write(src, name)
            if description is not None:
                text = (
                    description
                    if isinstance(description, str)
                    else "".join(f"{k}: {v}\n" for k, v in description.items())
                )
                zf.writestr("description.txt", text)
        os.replace(tmp, zip_path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return zip_path


def _official_needed(dataset_root: Path, sequence: str) -> tuple[list[str], list[tuple[Path, str]]]:
    """The official validator's view of one sequence: ``(necessary, pairs)``.

    ``necessary`` is one member name ``sequences/SS/predictions/<stem>.label`` per entry of ``voxels/`` -- *every*
    entry, not only the ``.bin`` files, so a ``.label``/``.invalid``/``.occluded`` next to a ``.bin`` counts again
    (duplicates kept) -- and ``pairs`` zips the sorted ``.bin`` files with the sorted ``necessary`` names, the
    pairs whose sizes it compares (validate_submission.py, completion task).
    """
    vdir = dataset_root / "sequences" / sequence / "voxels"
    entries = os.listdir(vdir)
    voxel_files = sorted(vdir / f for f in entries if f.endswith(".bin"))
    necessary = sorted(f"sequences/{sequence}/predictions/{os.path.splitext(f)[0]}.label" for f in entries)
    return necessary, list(zip(voxel_files, necessary, strict=False))


def check_submission_dataset(dataset_root: str | os.PathLike, sequences: Sequence[int | str] = TEST_SEQUENCES) -> None:
    """Raise ``ValueError`` unless the official validator can accept *some* zip for this dataset: every
    ``sequences/SS/voxels/`` must exist and hold only ``*.bin`` files (what the public test set holds). Any other
    entry there (e.g. the ``.label``/``.invalid``/``.occluded`` of a tree with ground truth) is counted by the
    validator as one more needed prediction, so it rejects every honest zip ("unneeded predictions")."""
    for s in (sequence_name(q) for q in sequences):
        vdir = Path(dataset_root) / "sequences" / s / "voxels"
        if not vdir.is_dir():
            raise FileNotFoundError(f"dataset voxel folder {str(vdir)!r} not found (the validator lists it)")
        other = sorted(f for f in os.listdir(vdir) if not f.endswith(".bin"))
        if other:
            raise ValueError(
                f"dataset voxel folder {str(vdir)!r} holds {len(other)} entries besides the .bin files (e.g. "
                f"{other[:3]}): the official validator counts every entry of voxels/ as a needed prediction, so it "
                "rejects any zip of this test sequence; a test sequence holds only voxels/*.bin (regenerate it "
                "with `voxdet-jax synth`, which writes test sequences 11-21 without ground truth, or move the "
                "other files out)"
            )


def validate_submission_zip(
    zip_path: str | os.PathLike,
    dataset_root: str | os.PathLike,
    *,
    sequences: Sequence[int | str] = TEST_SEQUENCES,
) -> int:
    """The checks of semantic-kitti-api ``validate_submission.py --task completion``, step by step, so that a
    zip it rejects is rejected here too.

    1. the name ends in ``.zip``; 2. directory entries ``sequences/``, ``sequences/SS/``,
    ``sequences/SS/predictions/`` exist; 3. for each sequence, the sorted ``voxels/*.bin`` files paired with the
    sorted needed names (one ``<stem>.label`` per entry of ``voxels/``, whatever its extension): each paired
    name is in the zip with ``2 * 8 * size(.bin)`` bytes; 4. the zip holds exactly as many files (besides
    ``description.txt``) as there are needed names. The official script always checks sequences 11..21
    (``sequences`` is for checking a part).

    Returns the number of prediction files checked; raises ``ValueError`` describing the first problems.
    """
    zip_path = Path(zip_path)
    if not str(zip_path).endswith(".zip"):
        raise ValueError(f"{zip_path}: competition bundle must end with '.zip'")
    seqs = [sequence_name(s) for s in sequences]
    try:
        with zipfile.ZipFile(zip_path) as zf:
            infos = zf.infolist()
    except zipfile.BadZipFile as err:
        raise ValueError(f"{str(zip_path)!r} is not a readable zip archive (truncated or corrupt?): {err}") from None
    missing_dirs = [str(d) for s in seqs if not (d := Path(dataset_root) / "sequences" / s / "voxels").is_dir()]
    if missing_dirs:
        raise FileNotFoundError(f"dataset voxel folders not found: {missing_dirs}")
    dirs = {i.filename for i in infos if i.filename.endswith("/")}
    files = {i.filename: i.file_size for i in infos if not i.filename.endswith("/")}
    files.pop("description.txt", None)
    problems = []
    for d in ["sequences/"] + [x for s in seqs for x in (f"sequences/{s}/", f"sequences/{s}/predictions/")]:
        if d not in dirs:
            problems.append(f"directory entry {d!r} missing inside zip")
    necessary: list[str] = []
    checked = 0
    for s in seqs:
        needed, pairs = _official_needed(Path(dataset_root), s)
        necessary += needed
        for voxel_file, name in pairs:
            size = voxel_file.stat().st_size * 8 * 2
            checked += 1
            if name not in files:
                problems.append(f"{name!r} is missing inside zip")
            elif files[name] != size:
                problems.append(f"{name!r} should have {size // 2} labels, found {files[name] / 2:g}")
    if len(necessary) != len(files):
        extra = sorted(set(files) - set(necessary))
        others = len(necessary) - checked
        why = f", e.g. {extra[:10]}" if extra else ""
        if others:
            why += (f"; the dataset's voxels/ folders hold {others} entries besides the .bin files, each counted as "
                    "a needed prediction (see check_submission_dataset)")  # fmt: skip
        problems.append(f"zip contains unneeded predictions: {len(files)} files for {len(necessary)} needed names{why}")
    if problems:
        more = f" (and {len(problems) - 10} more)" if len(problems) > 10 else ""
        raise ValueError(f"{zip_path}: " + "; ".join(problems[:10]) + more)
    return checked

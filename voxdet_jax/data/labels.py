"""Class tables of SemanticKITTI (20 SSC classes) and SSCBench-KITTI-360 (19 classes): names, raw-id maps, the
completion remap LUT with its 255 rule, official colours, class frequencies and CE class weights.

Everything about a dataset's classes lives here, in ONE table per dataset (``_SEMANTIC_KITTI_ROWS`` /
``_KITTI360_ROWS``): each row is ``(learning id, name, raw ids mapped to it, raw id it maps back to)``.
``learning_map`` (raw -> learning) and ``learning_map_inv`` (learning -> raw) are both derived from that
table, so they cannot disagree.

Sources (see ``shared/spec/semantickitti_format.md`` §1.6, §1.7, §3 and ``official_voxdet.md`` §5):

* ``learning_map`` / ``learning_map_inv`` / ``color_map``: semantic-kitti-api
  ``config/semantic-kitti.yaml`` and SSCBench ``kitti360.yaml``. ``color_map`` there is **BGR** per raw id;
  :attr:`LabelSet.colors` holds **RGB** ``uint8`` per learning id, taken from the raw id
  ``learning_map_inv[c]``. KITTI-360 uses the same per-raw-id colours (SSCBench's yaml copies the
  SemanticKITTI colour map).
* Class frequencies: ``semantic_kitti_class_frequencies`` (MonoScene / VoxDet / CGFormer) and
  ``kitti_360_class_frequencies`` (SSCBench / VoxDet KITTI-360 config). The CE weights ``1/ln(freq + 0.001)``
  computed from them reproduce the weights listed in ``official_voxdet.md`` §5 to the printed 6 decimals
  (tested).
* The remap LUT (``evaluate_completion.py`` / ``io_data._get_remap_lut``): int table of length
  ``max raw key + 100`` (359), zero-filled, filled from learning_map, then every 0 entry becomes 255 and
  entry 0 is set back to 0. So raw 0 -> 0, raw ids mapped to 0 (1 outlier, 52, 99 for SemanticKITTI) -> 255,
  raw ids in ``0..358`` missing from the map -> 255. Raw ids ``>= 359`` make the official code raise
  ``IndexError``; :func:`remap_raw_to_learning` raises ``ValueError`` naming them (or maps them to 255 with
  ``out_of_range="ignore"``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

IGNORE: int = 255
"""The ignore label used by every target, loss and metric (``ignore_index=255`` in the official code)."""

THING_NAMES: tuple[str, ...] = (
    "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist", "motorcyclist",
)  # fmt: skip
"""The countable classes of the panoptic benchmarks (SemanticKITTI panoptic, PaSCo): instances and boxes are
made for these; every other non-empty class is "stuff" (one segment per frame)."""
OPTIONAL_THING_NAMES: tuple[str, ...] = ("pole", "traffic-sign", "trunk")
"""Classes of thin, countable objects that count as things only on request (``LabelSet.thing_ids(optional=True)``)."""

# semantic-kitti.yaml ``labels`` (raw id -> raw name), shared by SemanticKITTI and SSCBench-KITTI-360.
RAW_NAMES: Mapping[int, str] = {
    0: "unlabeled",
    1: "outlier",
    10: "car",
    11: "bicycle",
    13: "bus",
    15: "motorcycle",
    16: "on-rails",
    18: "truck",
    20: "other-vehicle",
    30: "person",
    31: "bicyclist",
    32: "motorcyclist",
    40: "road",
    44: "parking",
    48: "sidewalk",
    49: "other-ground",
    50: "building",
    51: "fence",
    52: "other-structure",
    60: "lane-marking",
    70: "vegetation",
    71: "trunk",
    72: "terrain",
    80: "pole",
    81: "traffic-sign",
    99: "other-object",
    252: "moving-car",
    253: "moving-bicyclist",
    254: "moving-person",
    255: "moving-motorcyclist",
    256: "moving-on-rails",
    257: "moving-bus",
    258: "moving-truck",
    259: "moving-other-vehicle",
}

# semantic-kitti.yaml ``color_map`` (raw id -> **BGR**), verbatim values.
RAW_COLORS_BGR: Mapping[int, tuple[int, int, int]] = {
    0: (0, 0, 0),
    1: (0, 0, 255),
    10: (245, 150, 100),
    11: (245, 230, 100),
    13: (250, 80, 100),
    15: (150, 60, 30),
    16: (255, 0, 0),
    18: (180, 30, 80),
    20: (255, 0, 0),
    30: (30, 30, 255),
    31: (200, 40, 255),
    32: (90, 30, 150),
    40: (255, 0, 255),
    44: (255, 150, 255),
    48: (75, 0, 75),
    49: (75, 0, 175),
    50: (0, 200, 255),
    51: (50, 120, 255),
    52: (0, 150, 255),
    60: (170, 255, 150),
    70: (0, 175, 0),
    71: (0, 60, 135),
    72: (80, 240, 150),
    80: (150, 240, 255),
    81: (0, 0, 255),
    99: (255, 255, 50),
    252: (245, 150, 100),
    253: (200, 40, 255),
    254: (30, 30, 255),
    255: (90, 30, 150),
    256: (255, 0, 0),
    257: (250, 80, 100),
    258: (180, 30, 80),
    259: (255, 0, 0),
}

# THE SemanticKITTI table: (learning id, name, raw ids -> this id, inverse raw id). Raw ids listed under 0
# other than 0 itself become 255 through the completion LUT.
_SEMANTIC_KITTI_ROWS: tuple[tuple[int, str, tuple[int, ...], int], ...] = (
    (0, "empty", (0, 1, 52, 99), 0),
    (1, "car", (10, 252), 10),
    (2, "bicycle", (11,), 11),
    (3, "motorcycle", (15,), 15),
    (4, "truck", (18, 258), 18),
    (5, "other-vehicle", (13, 16, 20, 256, 257, 259), 20),
    (6, "person", (30, 254), 30),
    (7, "bicyclist", (31, 253), 31),
    (8, "motorcyclist", (32, 255), 32),
    (9, "road", (40, 60), 40),
    (10, "parking", (44,), 44),
    (11, "sidewalk", (48,), 48),
    (12, "other-ground", (49,), 49),
    (13, "building", (50,), 50),
    (14, "fence", (51,), 51),
    (15, "vegetation", (70,), 70),
    (16, "trunk", (71,), 71),
    (17, "terrain", (72,), 72),
    (18, "pole", (80,), 80),
    (19, "traffic-sign", (81,), 81),
)

# MonoScene / VoxDet ``semantic_kitti_class_frequencies`` (voxel counts of the training set per learning id).
_SEMANTIC_KITTI_FREQUENCIES = (
    5.41773033e09,
    1.57835390e07,
    1.25136000e05,
    1.18809000e05,
    6.46799000e05,
    8.21951000e05,
    2.62978000e05,
    2.83696000e05,
    2.04750000e05,
    6.16887030e07,
    4.50296100e06,
    4.48836500e07,
    2.26992300e06,
    5.68402180e07,
    1.57196520e07,
    1.58442623e08,
    2.06162300e06,
    3.69705220e07,
    1.15198800e06,
    3.34146000e05,
)

# THE SSCBench-KITTI-360 table (kitti360.yaml). Raw 1, 31, 32, 71, 253, 255 map to 0 and so become 255.
_KITTI360_ROWS: tuple[tuple[int, str, tuple[int, ...], int], ...] = (
    (0, "empty", (0, 1, 31, 32, 71, 253, 255), 0),
    (1, "car", (10, 252), 10),
    (2, "bicycle", (11,), 11),
    (3, "motorcycle", (15,), 15),
    (4, "truck", (18, 258), 18),
    (5, "other-vehicle", (13, 16, 20, 256, 257, 259), 20),
    (6, "person", (30, 254), 30),
    (7, "road", (40, 60), 40),
    (8, "parking", (44,), 44),
    (9, "sidewalk", (48,), 48),
    (10, "other-ground", (49,), 49),
    (11, "building", (50,), 50),
    (12, "fence", (51,), 51),
    (13, "vegetation", (70,), 70),
    (14, "terrain", (72,), 72),
    (15, "pole", (80,), 80),
    (16, "traffic-sign", (81,), 81),
    (17, "other-structure", (52,), 52),
    (18, "other-object", (99,), 99),
)

# SSCBench ``kitti_360_class_frequencies`` (also in VoxDet's KITTI-360 config).
_KITTI360_FREQUENCIES = (
    2264087502,
    20098728,
    104972,
    96297,
    1149426,
    4051087,
    125103,
    105540713,
    16292249,
    45297267,
    14454132,
    110397082,
    6766219,
    295883213,
    50037503,
    1561069,
    406330,
    30516166,
    1950115,
)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class LabelSet:
    """One dataset's classes, built from its single table of rows.

    Attributes:
      name: ``"semantickitti"`` or ``"kitti360"``.
      class_names: ``(C,)`` learning-class names, index = learning id (0 = ``"empty"``).
      learning_map: raw id -> learning id, exactly the yaml ``learning_map`` (raw ids that map to 0 included).
      learning_map_inv: ``(C,)`` int, learning id -> raw id (yaml ``learning_map_inv``).
      colors: ``(C, 3)`` uint8 **RGB**, official colour of the raw id ``learning_map_inv[c]``.
      class_frequencies: ``(C,)`` float64 training voxel counts (official configs).
      remap_lut: ``(max_raw + 100,)`` uint8 completion LUT (raw -> learning id or 255), see module docstring.
      inverse_lut: ``(256,)`` uint16, learning id -> raw id; entries ``>= C`` (incl. 255) are 0.
      ignore: the ignore label, 255.
    """

    name: str
    class_names: tuple[str, ...]
    learning_map: Mapping[int, int]
    learning_map_inv: tuple[int, ...]
    colors: np.ndarray
    class_frequencies: np.ndarray
    remap_lut: np.ndarray
    inverse_lut: np.ndarray
    ignore: int = IGNORE

    def thing_ids(self, optional: bool = False) -> tuple[int, ...]:
        """Learning ids of the "thing" classes present in this table (:data:`THING_NAMES`, plus
        :data:`OPTIONAL_THING_NAMES` with ``optional``), ascending."""
        names = THING_NAMES + (OPTIONAL_THING_NAMES if optional else ())
        return tuple(i for i, n in enumerate(self.class_names) if n in names)

    def stuff_ids(self, optional: bool = False) -> tuple[int, ...]:
        """Learning ids of the non-empty classes that are not :meth:`thing_ids` (same ``optional``), ascending."""
        things = set(self.thing_ids(optional))
        return tuple(i for i in range(1, self.num_classes) if i not in things)

    @property
    def num_classes(self) -> int:
        """Number of learning classes C (20 for SemanticKITTI, 19 for KITTI-360), empty included."""
        return len(self.class_names)

    @classmethod
    def from_rows(
        cls,
        name: str,
        rows: tuple[tuple[int, str, tuple[int, ...], int], ...],
        frequencies: tuple[float, ...],
    ) -> LabelSet:
        """Build a LabelSet from ``(learning id, name, raw ids, inverse raw id)`` rows (ids 0..C-1)."""
        ids = [r[0] for r in rows]
        if ids != list(range(len(rows))):
            raise ValueError(f"{name}: learning ids must be 0..{len(rows) - 1} in order, got {ids}")
        if len(frequencies) != len(rows):
            raise ValueError(f"{name}: {len(frequencies)} frequencies for {len(rows)} classes")
        learning_map: dict[int, int] = {}
        for lid, _, raws, inv in rows:
            if inv not in raws:
                raise ValueError(f"{name}: inverse raw id {inv} of class {lid} not among its raw ids {raws}")
            for r in raws:
                if r in learning_map:
                    raise ValueError(f"{name}: raw id {r} listed twice")
                learning_map[r] = lid
        size = max(learning_map) + 100  # the official "max key + 100" (359)
        lut = np.zeros(size, np.int32)
        for r, lid in learning_map.items():
            lut[r] = lid
        lut[lut == 0] = IGNORE
        lut[0] = 0
        inv = tuple(r[3] for r in rows)
        inverse_lut = np.zeros(256, np.uint16)
        inverse_lut[: len(inv)] = inv
        colors = np.array([RAW_COLORS_BGR[r][::-1] for r in inv], dtype=np.uint8)
        return cls(
            name=name,
            class_names=tuple(r[1] for r in rows),
            learning_map=dict(sorted(learning_map.items())),
            learning_map_inv=inv,
            colors=_readonly(colors),
            class_frequencies=_readonly(np.asarray(frequencies, np.float64)),
            remap_lut=_readonly(lut.astype(np.uint8)),
            inverse_lut=_readonly(inverse_lut),
        )


SEMANTIC_KITTI: LabelSet = LabelSet.from_rows("semantickitti", _SEMANTIC_KITTI_ROWS, _SEMANTIC_KITTI_FREQUENCIES)
KITTI360: LabelSet = LabelSet.from_rows("kitti360", _KITTI360_ROWS, _KITTI360_FREQUENCIES)

SEMANTIC_KITTI_CLASSES: tuple[str, ...] = SEMANTIC_KITTI.class_names
KITTI360_CLASSES: tuple[str, ...] = KITTI360.class_names

LABEL_SETS: Mapping[str, LabelSet] = {"semantickitti": SEMANTIC_KITTI, "kitti360": KITTI360}


def get_labelset(name: str | LabelSet) -> LabelSet:
    """``"semantickitti"`` / ``"kitti360"`` (or a LabelSet, returned as is) -> LabelSet."""
    if isinstance(name, LabelSet):
        return name
    key = name.lower().replace("-", "").replace("_", "")
    if key not in LABEL_SETS:
        raise ValueError(f"unknown dataset {name!r}; expected one of {sorted(LABEL_SETS)}")
    return LABEL_SETS[key]


def remap_raw_to_learning(
    raw: np.ndarray, labelset: LabelSet | str = SEMANTIC_KITTI, *, out_of_range: str = "raise"
) -> np.ndarray:
    """Raw ids -> learning ids with the official completion LUT (255 rule included).

    Args:
      raw: integer array of any shape (uint16 voxel ``.label`` content, or uint32 point labels already
        ``& 0xFFFF``).
      labelset: :data:`SEMANTIC_KITTI` or :data:`KITTI360` (or their names).
      out_of_range: ``"raise"`` (default; the official code raises IndexError) or ``"ignore"`` (-> 255) for
        raw ids ``>= len(labelset.remap_lut)`` (359).

    Returns:
      uint8 array, same shape, values in ``0..C-1`` or 255.

    Official counterpart: ``remap_lut[raw]`` in ``evaluate_completion.py`` / ``tools/preprocess.py``.
    """
    ls = get_labelset(labelset)
    raw = np.asarray(raw)
    if not np.issubdtype(raw.dtype, np.integer):
        raise ValueError(f"raw: expected an integer array, got dtype {raw.dtype}")
    lut = ls.remap_lut
    if raw.size:
        lo, hi = int(raw.min()), int(raw.max())
        if lo < 0 or hi >= lut.size:
            if out_of_range == "raise":
                bad = np.unique(raw[(raw < 0) | (raw >= lut.size)])[:10]
                raise ValueError(
                    f"raw: ids outside 0..{lut.size - 1} of the {ls.name} remap LUT: {bad.tolist()} "
                    "(pass out_of_range='ignore' to map them to 255)"
                )
            if out_of_range != "ignore":
                raise ValueError(f"out_of_range: expected 'raise' or 'ignore', got {out_of_range!r}")
            inside = (raw >= 0) & (raw < lut.size)
            out = np.full(raw.shape, IGNORE, np.uint8)
            out[inside] = lut[raw[inside]]
            return out
    return lut[raw]


def learning_to_raw(
    labels: np.ndarray, labelset: LabelSet | str = SEMANTIC_KITTI, *, ignore_to: int | None = None
) -> np.ndarray:
    """Learning ids -> uint16 raw ids through ``learning_map_inv`` (what prediction ``.label`` files hold).

    Args:
      labels: integer array of any shape with values in ``0..C-1`` (255 allowed only with ``ignore_to``).
      labelset: the dataset's LabelSet or name.
      ignore_to: raw id to write for 255 voxels (e.g. 0). ``None`` (default) raises on any 255.

    Returns:
      uint16 array, same shape.

    Official counterpart: ``inv_map[pred].astype(np.uint16)`` in VoxDet's ``--test_mapping`` save path.
    Raises ``ValueError`` naming the offending values when a label is outside ``0..C-1`` (writing such ids
    is exactly what makes the official evaluator crash, spec §2).
    """
    ls = get_labelset(labelset)
    labels = np.asarray(labels)
    if not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"labels: expected an integer array, got dtype {labels.dtype}")
    c = ls.num_classes
    bad_mask = (labels < 0) | (labels >= c)
    if ignore_to is not None:
        bad_mask &= labels != IGNORE
    if bad_mask.any():
        bad = np.unique(labels[bad_mask])[:10]
        raise ValueError(f"labels: values {bad.tolist()} are not {ls.name} learning ids 0..{c - 1}")
    table = ls.inverse_lut.copy()
    if ignore_to is not None:
        table[IGNORE] = ignore_to
    return table[labels.astype(np.intp)]


def class_weights(labelset: LabelSet | str = SEMANTIC_KITTI) -> np.ndarray:
    """CE class weights ``1 / ln(freq + 0.001)``, computed in float64 then cast to float32, shape ``(C,)``.

    Official counterpart: ``class_weights = torch.from_numpy(1 / np.log(class_frequencies + 0.001))``.
    """
    ls = get_labelset(labelset)
    return (1.0 / np.log(ls.class_frequencies + 0.001)).astype(np.float32)


def colorize(
    labels: np.ndarray,
    labelset: LabelSet | str = SEMANTIC_KITTI,
    *,
    ignore_color: tuple[int, int, int] = (255, 255, 255),
) -> np.ndarray:
    """Learning ids (any shape) -> RGB uint8 ``(..., 3)`` with the official colours; 255 and unknown ids get
    ``ignore_color``."""
    ls = get_labelset(labelset)
    palette = np.tile(np.asarray(ignore_color, np.uint8), (256, 1))
    palette[: ls.num_classes] = ls.colors
    labels = np.asarray(labels)
    if not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"labels: expected an integer array, got dtype {labels.dtype}")
    return palette[np.clip(labels, 0, 255).astype(np.intp)]

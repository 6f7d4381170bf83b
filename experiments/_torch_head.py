"""A torch port of the released ``VoxDetHead`` forward and its losses: the live reference of ``bench_model.py``.

Written from ``shared/spec/official_voxdet.md`` §1.6 and §5 in the released code's style (NCDHW tensors,
``F.grid_sample`` on ``generate_grid``, ``F.interpolate``, MonoScene's per-class loop for ``sem_scal_loss``), so
that the benchmark times what the official head costs on this CPU, in the same run and environment as the JAX
head. Parameter names are the official ``pts_bbox_head`` keys, so :func:`voxdet_jax.porting.torch_state.
export_torch_state_dict` of a JAX ``VoxDetHead`` loads with ``load_state_dict(strict=True)``;
``tests/experiments/test_torch_head.py`` checks outputs, losses and gradients against the JAX head, and
``tests/test_losses.py`` uses its ``sem_scal_loss`` / ``geo_scal_loss`` as the live torch reference of the losses.

Only imported where torch is installed (the test extra).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def _branch(cin: int, mid: int, cout: int, groups: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv3d(cin, mid, 3, padding=1, bias=False),
        nn.GroupNorm(groups, mid),
        nn.ReLU(inplace=True),
        nn.Conv3d(mid, cout, 1, bias=False),
    )


def generate_grid(offsets: torch.Tensor) -> list[torch.Tensor]:
    """Released ``generate_grid``: 6 grids ``[B, X, Y, Z, 3]`` from sigmoid offsets ``[B, 6, X, Y, Z]``."""
    b, _, nx, ny, nz = offsets.shape
    sizes = (nx, ny, nz)
    dev, dt = offsets.device, offsets.dtype
    ii, jj, kk = torch.meshgrid(*(torch.arange(n, device=dev, dtype=dt) for n in sizes), indexing="ij")
    base = [c.expand(b, nx, ny, nz) for c in (ii, jj, kk)]
    grids = []
    for d in range(6):
        ax, sign = d // 2, (1.0 if d % 2 == 0 else -1.0)
        comps = []
        for a in range(3):
            n1 = float(sizes[a] - 1)
            c = base[a]
            if a == ax:
                c = torch.clamp(c + sign * offsets[:, d] * n1, 0.0, n1)
            comps.append(2.0 * c / n1 - 1.0)
        grids.append(torch.stack(comps, dim=-1))
    return grids


class VoxelAttentionAggregation(nn.Module):
    def __init__(self, c: int, groups: int = 32):
        super().__init__()
        self.query_conv = nn.Conv3d(c, c, 1, bias=False)
        self.key_conv = nn.Conv3d(c, c, 1, bias=False)
        self.value_conv = nn.Conv3d(c, c, 1, bias=False)
        self.out_conv = nn.Conv3d(c, c, 1, bias=False)
        self.query_norm = nn.GroupNorm(groups, c)
        self.key_norm = nn.GroupNorm(groups, c)
        self.value_norm = nn.GroupNorm(groups, c)
        self.out_norm = nn.GroupNorm(groups, c)

    def forward(self, x: torch.Tensor, grids: list[torch.Tensor]) -> torch.Tensor:
        b, c = x.shape[:2]
        f = F.interpolate(x, scale_factor=0.5, mode="trilinear", align_corners=False)
        s = torch.stack(
            [F.grid_sample(f, g, mode="bilinear", padding_mode="zeros", align_corners=False) for g in grids], 1
        )
        s = s.reshape(b * 6, c, *f.shape[2:])
        q = self.query_norm(self.query_conv(f))
        k = self.key_norm(self.key_conv(s)).reshape(b, 6, c, *f.shape[2:])
        v = self.value_norm(self.value_conv(s)).reshape(b, 6, c, *f.shape[2:])
        attn = torch.softmax((q.unsqueeze(1) * k).sum(2) / math.sqrt(c), dim=1)
        agg = (attn.unsqueeze(2) * v).sum(1)
        up = F.interpolate(agg, size=x.shape[2:], mode="trilinear", align_corners=False)
        return self.out_norm(self.out_conv(up + x))


class VoxDetHead(nn.Module):
    """Released ``VoxDetHead`` (shipped config): returns ``(logits [B,K,*out], offsets [B,6,X/2,Y/2,Z/2])``."""

    def __init__(
        self, c: int = 128, num_classes: int = 20, layers: int = 4, groups: int = 32, out_shape=(256, 256, 32)
    ):
        super().__init__()
        self.out_shape = tuple(out_shape)
        self.bbox_convs = nn.ModuleList([_branch(c, c // 2, 6, groups)])
        self.cls_convs = nn.ModuleList([_branch(c, c // 2, num_classes, groups)])
        self.refine_conv = nn.ModuleList([VoxelAttentionAggregation(c, groups) for _ in range(layers)])

    def forward(self, cls_feat: torch.Tensor, box_feat: torch.Tensor):
        r = self.bbox_convs[0](box_feat)
        offsets = torch.sigmoid(F.interpolate(r, scale_factor=0.5, mode="trilinear", align_corners=False))
        grids = generate_grid(offsets)
        feats = cls_feat
        for layer in self.refine_conv:
            feats = layer(feats, grids)
        logits = F.interpolate(self.cls_convs[0](feats), size=self.out_shape, mode="trilinear", align_corners=False)
        return logits, offsets


def _bce_one(x: torch.Tensor) -> torch.Tensor:
    return F.binary_cross_entropy(x, torch.ones_like(x))


def sem_scal_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """MonoScene ``sem_scal_loss`` as released (a loop over classes)."""
    pred = F.softmax(pred, dim=1)
    loss, count = 0.0, 0
    mask = target != 255
    n_classes = pred.shape[1]
    for i in range(n_classes):
        p = pred[:, i][mask]
        t = target[mask]
        completion_target = torch.ones_like(t)
        completion_target[t != i] = 0
        completion_target_ori = torch.ones_like(t).float()
        completion_target_ori[t != i] = 0
        if torch.sum(completion_target) > 0:
            count += 1.0
            nominator = torch.sum(p * completion_target)
            loss_class = 0
            if torch.sum(p) > 0:
                loss_class += _bce_one(nominator / torch.sum(p))
            if torch.sum(completion_target) > 0:
                loss_class += _bce_one(nominator / torch.sum(completion_target))
            if torch.sum(1 - completion_target) > 0:
                specificity = torch.sum((1 - p) * (1 - completion_target)) / torch.sum(1 - completion_target)
                loss_class += _bce_one(specificity)
            loss += loss_class
    return loss / count


def geo_scal_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """MonoScene ``geo_scal_loss(non_empty_idx=0)`` as released."""
    pred = F.softmax(pred, dim=1)
    empty = pred[:, 0]
    nonempty = 1 - empty
    mask = target != 255
    nonempty_target = (target != 0)[mask].float()
    nonempty, empty = nonempty[mask], empty[mask]
    intersection = (nonempty_target * nonempty).sum()
    precision = intersection / (nonempty.sum() + 1e-5)
    recall = intersection / (nonempty_target.sum() + 1e-5)
    spec = ((1 - nonempty_target) * empty).sum() / ((1 - nonempty_target).sum() + 1e-5)
    return _bce_one(precision) + _bce_one(recall) + _bce_one(spec)


def reg_loss(offsets: torch.Tensor, gt_offset: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The released ``reg_loss`` (unmasked numerator, ``2 N_valid`` denominator; spec §5)."""
    gt_ = F.interpolate(gt_offset, scale_factor=0.25, mode="nearest")
    down = F.interpolate(target[:, None].float(), scale_factor=0.25, mode="nearest")[:, 0]
    n_valid = (down != 255).sum()
    return torch.abs(offsets - gt_).sum() / (2 * n_valid + 1e-6)


def head_loss(logits, offsets, target, gt_offset, class_weights):
    """LiDAR weights: CE 3, sem_scal 1, geo_scal 5, reg 1 (no aux head)."""
    ce = F.cross_entropy(logits, target.long(), weight=class_weights, ignore_index=255)
    return (
        3.0 * ce
        + sem_scal_loss(logits, target)
        + 5.0 * geo_scal_loss(logits, target)
        + reg_loss(offsets, gt_offset, target)
    )

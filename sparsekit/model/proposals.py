"""Image-lifted queries: a per-token 2D centre head whose best peaks, lifted to 3D by a
predicted depth, become reference points of decoder queries (as MV2D and Far3D seed queries
from 2D detections, and as StreamPETR's auxiliary 2D head supervises the image features).

The head reads the backbone's dense map (`[B * V, C, h, w]`, stride `patch`) and predicts per
token: a logit per class (is the projected centre of a box of that class in this cell), the log
of the centre's depth along the camera's z axis, and the centre's sub-cell offset. It is trained
by CenterNet's recipe: per class a Gaussian heat map around each visible box's projected centre
(Gaussian focal loss), with depth and offset supervised at the centre cell. The peaks of the
heat maps (cells that are the maximum of their 3x3 neighbourhood, CenterNet's NMS) of all views
of a sample, best first, are unprojected with the camera's calibration into the ego frame; those
points replace the learned anchors of the first `image_queries` queries, whose content adds a
projection of the token's feature to the point's embedding. Queries so start where the images
show objects, knowing what the image shows there; the decoder refines from there instead of
searching, and the dense, every-token supervision of the heat map teaches the backbone what
objects look like much faster than one-to-one matching alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sparsekit.model.deformable import MIN_DEPTH, Cameras, pixel_coordinates
from sparsekit.sparsity.losses import gaussian_focal_loss
from sparsekit.sparsity.stream import gather_rows

# Depth the untrained head predicts everywhere (metres): the middle of a 51.2 m range.
PRIOR_DEPTH = 20.0
# Class logit the untrained head predicts everywhere: 1% (RetinaNet's focal-loss start).
FOCAL_PRIOR_LOGIT = -math.log((1 - 0.01) / 0.01)
# Focal length over image width of a 70-degree horizontal field of view (nuScenes' front
# cameras): with `focal_depth`, the head's raw depth is the depth a camera of this focal length
# would see, and a view's own focal length scales it.
REFERENCE_FOCAL = 1 / (2 * math.tan(math.radians(35.0)))


@dataclass
class Proposals:
    """Per-token predictions of the centre head.

    Attributes:
        logits: `[B, V, N, K]` class logits (N = rows * cols tokens per view).
        log_depth: `[B, V, N]` log of the centre's camera-z depth in metres.
        offset: `[B, V, N, 2]` the centre's (du, dv) from the cell centre, in cells.
        grid: (rows, cols) of each view's token map.
        stride: pixels per token.
    """

    logits: Tensor
    log_depth: Tensor
    offset: Tensor
    grid: tuple[int, int]
    stride: int


def focal_log_scale(cams: Cameras) -> Tensor:
    """`[B, V]` log of each view's horizontal focal length relative to `REFERENCE_FOCAL`."""
    width = cams.image_size[1]
    return (cams.intrinsics[..., 0, 0].float() / (width * REFERENCE_FOCAL)).log()


def camera_channels(cams: Cameras, grid: tuple[int, int], stride: int) -> Tensor:
    """`[B * V, 3, rows, cols]` per cell: its centre's ray `((u - cx) / fx, (v - cy) / fy)`
    and the view's `focal_log_scale` (CAM-Convs' centred-coordinate and field-of-view maps)."""
    rows, cols = grid
    k = cams.intrinsics.float().flatten(0, 1)  # [B * V, 3, 3]
    device = k.device
    u = (torch.arange(cols, device=device) + 0.5) * stride - 0.5
    v = (torch.arange(rows, device=device) + 0.5) * stride - 0.5
    fx, fy = k[:, 0, 0].view(-1, 1, 1), k[:, 1, 1].view(-1, 1, 1)
    cx, cy = k[:, 0, 2].view(-1, 1, 1), k[:, 1, 2].view(-1, 1, 1)
    x = ((u.view(1, 1, cols) - cx) / fx).expand(-1, rows, cols)
    y = ((v.view(1, rows, 1) - cy) / fy).expand(-1, rows, cols)
    f = focal_log_scale(cams).flatten().view(-1, 1, 1).expand(-1, rows, cols)
    return torch.stack([x, y, f], 1)


class ProposalHead(nn.Module):
    """3x3 convolution, ReLU, then 1x1 to class logits, log depth and offset per token.

    With `focal_depth`, the predicted log depth adds `focal_log_scale` of the view: the same
    image evidence means proportionally more depth behind a longer lens (monocular detectors'
    "virtual depth"), so one head serves a rig's different cameras and every augmentation's
    resize. With `ray_channels`, the convolution also reads `camera_channels`: where each cell
    looks (a ground contact's depth follows from its ray) whatever crop or lens made the image.
    """

    def __init__(
        self,
        dim: int,
        hidden: int,
        num_classes: int,
        focal_depth: bool = False,
        ray_channels: bool = False,
    ) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.focal_depth = focal_depth
        self.ray_channels = ray_channels
        self.conv = nn.Conv2d(dim + 3 * ray_channels, hidden, 3, padding=1)
        self.out = nn.Conv2d(hidden, num_classes + 3, 1)
        bias = self.out.bias
        assert bias is not None  # Conv2d's default
        with torch.no_grad():
            self.out.weight.mul_(0.1)
            bias.zero_()
            bias[:num_classes] = FOCAL_PRIOR_LOGIT
            bias[num_classes] = math.log(PRIOR_DEPTH)

    def forward(
        self, features: Tensor, views: int, stride: int, cams: Cameras | None = None
    ) -> Proposals:
        """Predictions for features `[B * V, C, h, w]` of `views` cameras per sample (whose
        calibration `cams` the head needs with `focal_depth` or `ray_channels`)."""
        bv, _, h, w = features.shape
        k = self.num_classes
        if (self.focal_depth or self.ray_channels) and cams is None:
            raise ValueError(
                "focal_depth, ray_channels: the centre head needs the views' calibration"
            )
        if self.ray_channels:
            assert cams is not None
            rays = camera_channels(cams, (h, w), stride).to(features.dtype)
            features = torch.cat([features, rays], 1)
        out = self.out(F.relu(self.conv(features)))  # [B * V, K + 3, h, w]
        out = out.view(bv // views, views, k + 3, h * w)
        log_depth = out[:, :, k]
        if self.focal_depth:
            assert cams is not None
            log_depth = log_depth + focal_log_scale(cams).to(log_depth.dtype).unsqueeze(-1)
        return Proposals(
            logits=out[:, :, :k].transpose(-1, -2),
            log_depth=log_depth,
            offset=out[:, :, k + 1 :].transpose(-1, -2).tanh() * 0.5,
            grid=(h, w),
            stride=stride,
        )


@dataclass
class ProposalTargets:
    """What the centre head should predict.

    Attributes:
        heat: `[B, V, N, K]` per class a Gaussian heat map, exactly 1 at each box's centre cell.
        log_depth: `[B, V, N]` log depth of the box owning each centre cell (0 elsewhere).
        offset: `[B, V, N, 2]` sub-cell offset of that box's centre (0 elsewhere).
        centre: `[B, V, N]` True at centre cells.
    """

    heat: Tensor
    log_depth: Tensor
    offset: Tensor
    centre: Tensor


def proposal_targets(
    boxes: list[Tensor],
    labels: list[Tensor],
    cams: Cameras,
    grid: tuple[int, int],
    stride: int,
    num_classes: int,
) -> ProposalTargets:
    """Targets from each sample's training boxes `[M, >=6]` (ego frame, `[x, y, z, l, w, h,
    ...]`) and their class ids `[M]`.

    A box counts in every view where its centre projects inside the image in front of the
    camera. Its Gaussian's standard deviation is a third of the box's projected radius, at
    least half a cell (CenterNet's rule in spirit). Where two centres share a cell, the nearer
    box owns the depth and offset.
    """
    b, v = cams.intrinsics.shape[:2]
    rows, cols = grid
    h, w = cams.image_size
    device = cams.intrinsics.device
    heat = torch.zeros(b, v, rows * cols, num_classes, device=device)
    log_depth = torch.zeros(b, v, rows * cols, device=device)
    offset = torch.zeros(b, v, rows * cols, 2, device=device)
    centre = torch.zeros(b, v, rows * cols, dtype=torch.bool, device=device)
    cy, cx = torch.meshgrid(
        torch.arange(rows, device=device, dtype=torch.float32),
        torch.arange(cols, device=device, dtype=torch.float32),
        indexing="ij",
    )
    for i, (sample, label) in enumerate(zip(boxes, labels, strict=True)):
        if len(sample) == 0:
            continue
        sample = sample.float().to(device)
        label = label.long().to(device)
        uv, z = pixel_coordinates(
            sample[None, :, :3], cams.intrinsics[i : i + 1], cams.extrinsics[i : i + 1]
        )
        uv, z = uv[0], z[0]  # [V, M, 2], [V, M]
        inside = (z > MIN_DEPTH) & (uv[..., 0] >= -0.5) & (uv[..., 0] < w - 0.5)
        inside &= (uv[..., 1] >= -0.5) & (uv[..., 1] < h - 0.5)
        # Cell coordinates: the image spans [-0.5, W - 0.5] px, cells are `stride` wide.
        gx = (uv[..., 0] + 0.5) / stride
        gy = (uv[..., 1] + 0.5) / stride
        focal = cams.intrinsics[i, :, 0, 0].unsqueeze(-1)  # [V, 1]
        radius = focal * sample[:, 3:5].max(-1).values / 2 / z.clamp(min=MIN_DEPTH) / stride
        sigma = (radius / 3).clamp(min=0.5)
        d2 = (cx.flatten() + 0.5 - gx.unsqueeze(-1)) ** 2 + (
            cy.flatten() + 0.5 - gy.unsqueeze(-1)
        ) ** 2
        bump = torch.exp(-d2 / (2 * sigma.unsqueeze(-1) ** 2)) * inside.unsqueeze(-1)  # [V, M, N]
        # Per class, the largest bump of its boxes (bumps are >= 0, so zeros start the max).
        source = bump.transpose(1, 2)  # [V, N, M]
        heat[i] = heat[i].scatter_reduce(2, label.expand_as(source), source, "amax")
        col = gx.floor().clamp(0, cols - 1).long()
        row = gy.floor().clamp(0, rows - 1).long()
        cell = row * cols + col  # [V, M]
        # The nearest box whose centre falls in a cell owns it.
        depth = torch.where(inside, z, torch.full_like(z, math.inf))
        nearest = torch.full((v, rows * cols), math.inf, device=device)
        nearest = nearest.scatter_reduce(1, cell, depth, "amin")
        owner = inside & (depth == nearest.gather(1, cell))
        vi, mi = owner.nonzero(as_tuple=True)
        ci = cell[vi, mi]
        heat[i, vi, ci, label[mi]] = 1.0
        centre[i, vi, ci] = True
        log_depth[i, vi, ci] = z[vi, mi].log()
        offset[i, vi, ci, 0] = gx[vi, mi] - col[vi, mi].float() - 0.5
        offset[i, vi, ci, 1] = gy[vi, mi] - row[vi, mi].float() - 0.5
    return ProposalTargets(heat, log_depth, offset, centre)


def proposal_losses(props: Proposals, targets: ProposalTargets, weight: float) -> dict[str, Tensor]:
    """Gaussian focal loss on the heat maps, L1 on log depth and offset at centre cells."""
    heat = gaussian_focal_loss(props.logits, targets.heat)
    pos = targets.centre
    n = pos.sum().clamp(min=1)
    depth = (props.log_depth - targets.log_depth).abs()[pos].sum() / n
    offset = (props.offset - targets.offset).abs()[pos].sum() / n
    return {
        "proposal.heat": weight * heat,
        "proposal.depth": weight * depth,
        "proposal.offset": weight * offset,
    }


def peak_scores(props: Proposals) -> Tensor:
    """Each cell's best class probability where it is a 3x3 local maximum, else 0: `[B, V, N]`."""
    b, v, n, _ = props.logits.shape
    rows, cols = props.grid
    score = props.logits.detach().amax(-1).sigmoid().view(b * v, 1, rows, cols)
    peak = F.max_pool2d(score, 3, stride=1, padding=1) == score
    return (score * peak).view(b, v, n)


@torch.no_grad()
def lift_proposals(
    props: Proposals, cams: Cameras, count: int, pc_range: tuple[float, ...]
) -> tuple[Tensor, Tensor, Tensor]:
    """The `count` best heat-map peaks of each sample's views, lifted into the ego frame.

    Returns:
        metric points `[B, count, 3]` clamped into the detection range, their scores
        `[B, count]` (0 for cells taken after the peaks ran out), and their flat indices
        `[B, count]` into the views' tokens (`view * N + cell`).
    """
    b, v, n, _ = props.logits.shape
    rows, cols = props.grid
    scores, flat = peak_scores(props).flatten(1).topk(min(count, v * n), dim=1)
    view, cell = flat // n, flat % n
    row, col = (cell // cols).float(), (cell % cols).float()
    off = gather_rows(props.offset.flatten(1, 2), flat)
    depth = gather_rows(props.log_depth.flatten(1), flat).clamp(max=8.0).exp()
    u = (col + 0.5 + off[..., 0]) * props.stride - 0.5
    vv = (row + 0.5 + off[..., 1]) * props.stride - 0.5
    pix = torch.stack([u, vv, torch.ones_like(u)], -1) * depth.unsqueeze(-1)  # [B, k, 3]
    k_inv = torch.linalg.inv(cams.intrinsics.float())  # [B, V, 3, 3]
    ego_from_cam = torch.linalg.inv(cams.extrinsics.float())  # [B, V, 4, 4]
    batch = torch.arange(b, device=flat.device).unsqueeze(-1)
    cam = torch.einsum("bkij,bkj->bki", k_inv[batch, view], pix)
    pose = ego_from_cam[batch, view]  # [B, k, 4, 4]
    ego = torch.einsum("bkij,bkj->bki", pose[..., :3, :3], cam) + pose[..., :3, 3]
    lo = ego.new_tensor(pc_range[:3])
    hi = ego.new_tensor(pc_range[3:])
    return torch.maximum(torch.minimum(ego, hi), lo), scores, flat


__all__ = [
    "FOCAL_PRIOR_LOGIT",
    "PRIOR_DEPTH",
    "ProposalHead",
    "REFERENCE_FOCAL",
    "ProposalTargets",
    "Proposals",
    "camera_channels",
    "focal_log_scale",
    "lift_proposals",
    "peak_scores",
    "proposal_losses",
    "proposal_targets",
]

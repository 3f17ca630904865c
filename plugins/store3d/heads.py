"""SToRe3D's relevance heads: query relevance over `[q || c (|| e_t)]`, the ego-motion embedding,
and token relevance as the mean attention of the top-K relevant queries.

Every head reads detached inputs: relevance must not shape the detector's features, which
only the detection loss trains (the paper's stop-gradient).
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sparsekit.model.deformable import Cameras, project_points

# Attention log-prior of the views that do not see a query: e^-8 leaves them a little mass, so
# a query seen by no camera still attends by content.
PRIOR_FLOOR = -8.0
RELEVANT_PRIOR = 0.01
EGO_MOTION_DIM = 3  # (vx, vy, yaw rate) in the current ego frame


class EgoEmbedding(nn.Module):
    """`e_t`: an embedding `[B, E]` of the ego's motion `[B, 3]` (m/s, m/s, rad/s)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(EGO_MOTION_DIM, dim), nn.GELU(), nn.Linear(dim, dim))

    def forward(self, motion: Tensor) -> Tensor:
        """`e_t` `[B, E]` of motions `[B, 3]`."""
        return self.mlp(motion)


def ego_motion(batch: dict[str, Any] | None, size: int, device: torch.device) -> Tensor:
    """The ego's motion `[B, 3]` = (vx, vy, yaw rate) in its current frame, from what inference has.

    Read from `batch["ego_motion"]` `[B, 3]` if the data gives it; else derived from the
    previous keyframe's pose, `batch["prev_ego_pose"]` `[B, 4, 4]` (global-from-ego) and
    `batch["prev_timestamp"]` `[B]`, with `ego_pose` and `timestamp` (seconds); rows without a
    previous frame (time step <= 0) are at rest. Without either, zeros and a warning: the plan
    head then cannot condition on ego motion.
    """
    if batch is not None and "ego_motion" in batch:
        return torch.as_tensor(batch["ego_motion"], dtype=torch.float32, device=device)
    keys = ("prev_ego_pose", "prev_timestamp", "ego_pose", "timestamp")
    if batch is None or any(k not in batch for k in keys):
        warnings.warn(
            "store3d variant 'plan': the batch has neither 'ego_motion' nor 'prev_ego_pose' + "
            "'prev_timestamp'; the ego embedding sees the ego at rest",
            stacklevel=2,
        )
        return torch.zeros(size, EGO_MOTION_DIM, device=device)
    pose = torch.as_tensor(batch["ego_pose"], dtype=torch.float64, device=device)
    prev = torch.as_tensor(batch["prev_ego_pose"], dtype=torch.float64, device=device)
    now = torch.as_tensor(batch["timestamp"], dtype=torch.float64, device=device)
    dt = now - torch.as_tensor(batch["prev_timestamp"], dtype=torch.float64, device=device)
    rel = torch.linalg.solve(pose, prev)  # previous ego frame in the current one
    moving = dt > 0
    step = torch.where(moving, dt, torch.ones_like(dt)).unsqueeze(-1)
    # The ego came from rel's origin to 0: velocity is minus that offset over the time step.
    velocity = -rel[:, :2, 3] / step
    yaw_rate = -torch.atan2(rel[:, 1, 0], rel[:, 0, 0]).unsqueeze(-1) / step
    motion = torch.cat([velocity, yaw_rate], -1) * moving.unsqueeze(-1)
    return motion.float()


class QueryRelevanceHead(nn.Module):
    """`logit_j = u^T phi([q_j || c_j (|| e_t)])`: a two-layer GELU MLP, one logit per query.

    Args:
        dim: query width D (`q` and `c` are both D wide).
        hidden: hidden width of the MLP.
        ego_dim: width of `e_t`, 0 for the detection variant (no ego term).
    """

    def __init__(self, dim: int, hidden: int, ego_dim: int = 0) -> None:
        super().__init__()
        self.ego_dim = ego_dim
        self.mlp = nn.Sequential(
            nn.Linear(2 * dim + ego_dim, hidden), nn.GELU(), nn.Linear(hidden, 1)
        )
        # Few queries are relevant: start every one at 1% (the focal-loss prior), so the first
        # steps of the relevance loss are not spent pushing hundreds of negatives down.
        nn.init.constant_(self.mlp[-1].bias, -math.log((1 - RELEVANT_PRIOR) / RELEVANT_PRIOR))

    def forward(self, q: Tensor, context: Tensor, ego: Tensor | None = None) -> Tensor:
        """Relevance logits `[B, N]` of queries and contexts `[B, N, D]` (ego `[B, E]`)."""
        parts = [q.detach(), context.detach()]
        if self.ego_dim:
            if ego is None:
                raise ValueError("the plan relevance head needs the ego embedding e_t")
            parts.append(ego.unsqueeze(1).expand(-1, q.shape[1], -1))
        # In float32 under a bfloat16 autocast too: its 8-bit mantissa tied a tenth of the
        # logits (0.03 apart near the 1% prior), and the top-K relevant queries are a plain
        # top-k of them. A two-layer MLP over the queries costs little either way.
        with torch.autocast(q.device.type, enabled=False):
            return self.mlp(torch.cat(parts, -1).float()).squeeze(-1)


def prior_features(
    ref: Tensor,
    pos: Tensor,
    cams: Cameras,
    grid: tuple[int, int],
    sigma: float,
    view: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Query and token features whose dot product is the geometric attention log-prior.

    The prior of query j for token i in view v is a Gaussian in token units around the
    query's reference point projected into v (where the decoder's deformable attention will
    sample), `-|p_jv - p_i|^2 / (2 sigma^2)`, or `PRIOR_FLOOR` when v does not see the point.
    Expanding the square makes it the dot product of the query features
    `[row / s2, col / s2, -(row^2 + col^2) / (2 s2), 1]` (s2 = sigma^2; `[0, 0, PRIOR_FLOOR, 0]`
    where unseen) with the token features `[r, c, 1, -(r^2 + c^2) / (2 s2)]`, so the prior joins
    the content logits in the same matmul instead of costing passes over `[K, N]`.

    For a joint stream (one row per sample, `view` `[B, N]` the image of each token), the
    features are 4 per view side by side, the token's own in its view's slot and zeros in
    the others, so one product still picks each token's own view's prior.

    Args:
        ref: reference points `[B, K, 3]` (metric, ego frame).
        pos: grid positions (row, col) of the active tokens, `[B * V, N, 2]` (`[B, N, 2]`
            for a joint stream).
        grid: the token grid (rows, cols) of one image.
        view: the image of each token of a joint stream, or None.

    Returns:
        query features `[B * V, K, 4]` and token features `[B * V, N, 4]`; for a joint
        stream `[B, K, 4 V]` and `[B, N, 4 V]`.
    """
    b, k = ref.shape[:2]
    uv, valid = project_points(ref.float(), cams)  # [B, V, K, 2] in [-1, 1], [B, V, K]
    rows, cols = grid
    # In token units: token (r, c) spans [c, c + 1) x [r, r + 1) less half a token.
    col = (uv[..., 0] + 1) / 2 * cols - 0.5
    row = (uv[..., 1] + 1) / 2 * rows - 0.5
    inv = 1.0 / sigma**2
    seen = valid.to(col.dtype)
    q_geo = torch.stack(
        [
            row * inv * seen,
            col * inv * seen,
            torch.where(valid, -(row**2 + col**2) * (inv / 2), torch.full_like(row, PRIOR_FLOOR)),
            seen,
        ],
        -1,
    )  # [B, V, K, 4]
    p = pos.to(col.dtype)
    r, c = p[..., 0], p[..., 1]
    k_geo = torch.stack([r, c, torch.ones_like(r), -(r**2 + c**2) * (inv / 2)], -1)
    if view is None:
        return q_geo.flatten(0, 1), k_geo
    views = q_geo.shape[1]
    slot = F.one_hot(view, views).to(k_geo.dtype)  # [B, N, V]
    k_joint = (slot.unsqueeze(-1) * k_geo.unsqueeze(2)).flatten(2)  # [B, N, V * 4]
    return q_geo.transpose(1, 2).flatten(2), k_joint


def mean_attention(logits: Tensor, samples: int) -> Tensor:
    """`r_i = 1/K sum_j A_{j->i}`, with `A_j` the softmax of query j's logits over all views.

    Args:
        logits: `[B * V, K, N]` attention logits of K queries over the N tokens of each view
            (`[B, K, N]` over a joint stream's tokens of all views).
        samples: B.

    Returns:
        `[B * V, N]` (`[B, N]`), summing to 1 over each sample's tokens.
    """
    bv, k, n = logits.shape
    views = bv // samples
    grouped = logits.view(samples, views, k, n)
    top = grouped.detach().amax(dim=(1, 3), keepdim=True)  # [B, 1, K, 1]
    e = torch.exp(grouped - top)
    # Each query's row sums to 1 after dividing by its total; their mean is one batched matmul.
    weight = 1.0 / (k * e.sum(dim=(1, 3)))  # [B, K]
    weight = weight.unsqueeze(1).expand(samples, views, k).reshape(bv, 1, k)
    return torch.bmm(weight, e.view(bv, k, n)).view(bv, n)


class TokenRelevance(nn.Module):
    """Token relevance from a light attention of the top-K relevant queries over a sample's tokens.

    `A_{j->i} = softmax_i((W_q q_j) . (W_k x_i) / sqrt(d) + prior_ji)` over all tokens of all
    views of a sample at once (a query attends where it is seen; a per-view softmax would
    force every query to spend attention in every view), then `r_i = 1/K sum_j A_{j->i}`. One
    batched matmul covers all views; the prior (`prior_features`) is added by a second,
    4-deep one, and the mean over queries is a third.

    Args:
        token_dim: token width C.
        query_dim: query width D.
        attn_dim: width d of the projections.
        sigma: spread (tokens) of the projection prior, 0 for none.
    """

    def __init__(self, token_dim: int, query_dim: int, attn_dim: int, sigma: float) -> None:
        super().__init__()
        self.q_proj = nn.Linear(query_dim, attn_dim)
        self.k_proj = nn.Linear(token_dim, attn_dim)
        self.sigma = sigma

    def forward(
        self,
        tokens: Tensor,
        pos: Tensor,
        queries: Tensor,
        ref: Tensor,
        cams: Cameras | None,
        grid: tuple[int, int],
        view: Tensor | None = None,
    ) -> Tensor:
        """Log token relevance `[B * V, N]` of tokens `[B * V, N, C]` at grid positions `pos`
        (`[B, N]` of a joint stream's `[B, N, C]`, whose tokens are in images `view`).

        Args:
            queries: the top-K relevant queries `[B, K, D]`, at reference points `ref` `[B, K, 3]`.
            cams: the batch's calibration (None: no geometric prior).
            view: the image of each token of a joint stream `[B, N]`, or None.
        """
        b, k = queries.shape[:2]
        bv = tokens.shape[0]
        # In float32 under a bfloat16 autocast too: projected in bfloat16, the prior's squared
        # token coordinates were a few nats off near the peak (and on a GPU, whose autocast
        # keeps `pow` in float32, the in-place sum below met two dtypes and raised).
        with torch.autocast(tokens.device.type, enabled=False):
            q = self.q_proj(queries.detach().float()) / math.sqrt(self.q_proj.out_features)
            q = q.unsqueeze(1).expand(b, bv // b, k, -1).reshape(bv, k, -1)  # [B * V, K, d]
            keys = self.k_proj(tokens.detach().float())  # [B * V, N, d]
            logits = torch.bmm(q, keys.transpose(1, 2))  # [B * V, K, N]: all views at once
            if cams is not None and self.sigma > 0:
                # Detached like the queries: the anchors' positions are the detector's to learn.
                q_geo, k_geo = prior_features(ref.detach(), pos, cams, grid, self.sigma, view)
                # In place: the content matmul's output is not needed for its backward.
                logits = logits.baddbmm_(q_geo, k_geo.transpose(1, 2))
            r = mean_attention(logits, b)  # [B * V, N]
        # Scores are log-probabilities for Gumbel routing; the clamp keeps log finite where a
        # token got no attention at all (exp underflow).
        return torch.log(r.clamp(min=1e-30))


def batch_cameras(batch: dict[str, Any] | None, views: int) -> Cameras | None:
    """The batch's calibration as `Cameras`, or None when it carries none."""
    if batch is None or "intrinsics" not in batch or "extrinsics" not in batch:
        return None
    if "image_size" in batch:
        size = tuple(int(s) for s in torch.as_tensor(batch["image_size"]).flatten()[:2])
    elif "images" in batch:
        size = tuple(batch["images"].shape[-2:])
    else:
        return None
    intrinsics = torch.as_tensor(batch["intrinsics"]).float()
    if intrinsics.shape[1] != views:
        raise ValueError(
            f"intrinsics: {intrinsics.shape[1]} cameras in the batch, the detector has {views}"
        )
    return Cameras(intrinsics, torch.as_tensor(batch["extrinsics"]).float(), size)


__all__ = [
    "EgoEmbedding",
    "QueryRelevanceHead",
    "TokenRelevance",
    "batch_cameras",
    "ego_motion",
    "mean_attention",
    "prior_features",
]

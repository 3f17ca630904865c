"""Temporal query memory, StreamPETR style: the top-K queries of each frame propagate.

After decoding, the K queries with the highest max sigmoid class score are pushed (detached)
with their embedding, reference point, velocity, score and timestamp. Points and velocities
are kept in the global frame, so reading the memory at the next frame moves them into that
frame's ego frame exactly (and the points forward by velocity x elapsed time). The memory is a
FIFO of `frames` pushes, newest first, zeroed per batch element on a scene change.

StreamPETR moves its memory's reference points by the ego motion only and leaves the objects'
own motion to its motion-aware layer norm (`MotionNorm` here, which reads the same velocity and
elapsed time); moving them forward by the predicted velocity as well is this detector's
choice, and reaches the strategies that read the memory (ToC3D's history queries, SToRe3D's
propagated queries).

Lighter than StreamPETR, and so less temporal signal for the decoder to learn velocity from:
`MotionNorm` is one linear map of the raw `[vx, vy, dt]` onto the embeddings' scale and shift,
where StreamPETR's MLN is an MLP over a sine encoding of velocity, elapsed time and the relative
ego pose that modulates the positional embedding as well; and no time embedding is added to the
memory's or the current queries' positions (StreamPETR adds one of each entry's elapsed time).
The decoder's iterative refinement then re-derives a propagated query's position from its
refined centre, so after the first layer nothing marks where it came from.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from sparsekit.sparsity.stream import gather_rows


@dataclass
class MemoryState:
    """The memory as the current frame sees it (what `SiteContext.memory` holds).

    Entries are newest first: `[:, :K]` is the previous frame's top-K.

    Attributes:
        x: `[B, M, D]` query embeddings as they were pushed.
        ref: `[B, M, 3]` reference points, metric, in the current ego frame.
        velocity: `[B, M, 2]` velocities (m/s) in the current ego frame.
        dt: `[B, M]` seconds since the entry was pushed.
        score: `[B, M]` max sigmoid class score when pushed.
        valid: `[B, M]` whether the slot holds a query (False after a reset).
    """

    x: Tensor
    ref: Tensor
    velocity: Tensor
    dt: Tensor
    score: Tensor
    valid: Tensor

    @property
    def size(self) -> int:
        """Slots M."""
        return self.x.shape[1]

    def newest(self, k: int) -> MemoryState:
        """The `k` newest slots."""
        return self._slice(slice(0, k))

    def older(self, k: int) -> MemoryState:
        """The slots after the `k` newest."""
        return self._slice(slice(k, None))

    def _slice(self, s: slice) -> MemoryState:
        return MemoryState(
            x=self.x[:, s],
            ref=self.ref[:, s],
            velocity=self.velocity[:, s],
            dt=self.dt[:, s],
            score=self.score[:, s],
            valid=self.valid[:, s],
        )


def to_ego(points: Tensor, ego_pose: Tensor) -> Tensor:
    """Global points `[B, M, 3]` into the ego frame of `ego_pose` `[B, 4, 4]` (global-from-ego)."""
    rot, trans = ego_pose[:, :3, :3], ego_pose[:, :3, 3]
    return torch.einsum("bji,bmj->bmi", rot, points - trans.unsqueeze(1))


def to_global(points: Tensor, ego_pose: Tensor) -> Tensor:
    """Ego-frame points `[B, M, 3]` into the global frame."""
    rot, trans = ego_pose[:, :3, :3], ego_pose[:, :3, 3]
    return torch.einsum("bij,bmj->bmi", rot, points) + trans.unsqueeze(1)


def _planar(velocity: Tensor) -> Tensor:
    """`[..., 2]` velocities as `[..., 3]` vectors with zero vertical speed."""
    return torch.cat([velocity, torch.zeros_like(velocity[..., :1])], -1)


class QueryMemory:
    """The FIFO memory of propagated queries, kept between forward passes (never trained).

    Args:
        dim: query width D.
        top_k: queries pushed per frame.
        frames: pushes kept.
    """

    def __init__(self, dim: int, top_k: int, frames: int) -> None:
        self.dim, self.top_k, self.frames = dim, top_k, frames
        self._slots: dict[str, Tensor] | None = None
        self._scenes: list[str] = []
        self._frames: list[int] = []

    @property
    def size(self) -> int:
        """Slots M = frames x top-K."""
        return self.frames * self.top_k

    def reset(self) -> None:
        """Forget everything (e.g. before evaluation)."""
        self._slots = None
        self._scenes = []
        self._frames = []

    def read(self, batch: Mapping[str, Any]) -> MemoryState:
        """The memory in the batch's ego frames; resets the elements that start a scene, come
        from another scene than the slot's last frame, or do not follow that frame directly.

        Uses `ego_pose` `[B, 4, 4]`, `timestamp` `[B]`, `scene` list[str], `frame` `[B]`.
        """
        pose = batch["ego_pose"].to(torch.float64)
        b, device = pose.shape[0], pose.device
        if self._slots is None or self._slots["x"].shape[0] != b:
            self._slots = self._empty(b, device)
            self._scenes = list(batch["scene"])
            self._frames = [-1] * b
        elif self._slots["x"].device != device:  # restored from a checkpoint (read on the CPU)
            self._slots = {k: v.to(device) for k, v in self._slots.items()}
        frames = [int(f) for f in torch.as_tensor(batch["frame"]).tolist()]
        if len(self._frames) != b:  # a memory restored from before frames were kept
            self._frames = [f - 1 for f in frames]
        fresh = torch.tensor([f == 0 for f in frames], device=device)
        changed = torch.tensor(
            [
                new != old or f != last + 1
                for new, old, f, last in zip(
                    batch["scene"], self._scenes, frames, self._frames, strict=True
                )
            ],
            device=device,
        )
        self._scenes = list(batch["scene"])
        self._frames = frames
        keep = ~(fresh | changed)
        self._slots = {
            k: v * keep.view(-1, *[1] * (v.dim() - 1)).to(v.dtype) for k, v in self._slots.items()
        }
        s = self._slots
        now = torch.as_tensor(batch["timestamp"], dtype=torch.float64, device=device)
        dt = (now.unsqueeze(1) - s["time"]) * s["valid"]
        moved = s["ref"] + _planar(s["velocity"]) * dt.unsqueeze(-1)
        ref = to_ego(moved, pose)
        velocity = torch.einsum("bji,bmj->bmi", pose[:, :3, :3], _planar(s["velocity"]))[..., :2]
        dtype = s["x"].dtype
        return MemoryState(
            x=s["x"],
            ref=ref.to(dtype),
            velocity=velocity.to(dtype),
            dt=dt.to(dtype),
            score=s["score"],
            valid=s["valid"].bool(),
        )

    @torch.no_grad()
    def push(
        self, x: Tensor, ref: Tensor, velocity: Tensor, logits: Tensor, batch: Mapping[str, Any]
    ) -> None:
        """Push the top-K of this frame's queries.

        Args:
            x: `[B, Q, D]` final query embeddings.
            ref: `[B, Q, 3]` final box centres, ego frame.
            velocity: `[B, Q, 2]` final velocities, ego frame.
            logits: `[B, Q, K]` final class logits (denoising queries excluded).
        """
        if self._slots is None or self._slots["x"].shape[0] != x.shape[0]:
            raise RuntimeError("QueryMemory.push before read for this batch size")
        pose = batch["ego_pose"].to(torch.float64)
        score = logits.detach().sigmoid().amax(-1)
        k = min(self.top_k, x.shape[1])
        top = score.topk(k, dim=1).indices

        def pick(t: Tensor) -> Tensor:
            return gather_rows(t, top)

        now = torch.as_tensor(batch["timestamp"], dtype=torch.float64, device=x.device)
        new = {
            "x": pick(x.detach()).to(self._slots["x"].dtype),
            "ref": to_global(pick(ref.detach()).to(torch.float64), pose),
            "velocity": torch.einsum(
                "bij,bmj->bmi", pose[:, :3, :3], _planar(pick(velocity.detach()).to(torch.float64))
            )[..., :2],
            "time": now.unsqueeze(1).expand(-1, k),
            "score": pick(score),
            "valid": torch.ones_like(score[:, :k]),
        }
        self._slots = {
            name: torch.cat([new[name].to(old.dtype), old], 1)[:, : self.size]
            for name, old in self._slots.items()
        }

    def state_dict(self) -> dict[str, Any]:
        """The memory's contents, for checkpoints that resume a streaming run exactly."""
        return {
            "slots": dict(self._slots) if self._slots is not None else None,
            "scenes": list(self._scenes),
            "frames": list(self._frames),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict` returned; raises ValueError for contents this memory
        cannot have held (another width or size, a slot missing, values not finite)."""
        slots = dict(state["slots"]) if state["slots"] is not None else None
        scenes, frames = list(state["scenes"]), list(state.get("frames", []))
        if slots is not None:
            x = slots.get("x")
            b = x.shape[0] if isinstance(x, Tensor) and x.dim() else 0
            empty = self._empty(b, torch.device("cpu"))
            if set(slots) != set(empty):
                raise ValueError(f"memory slots {sorted(slots)}; expected {sorted(empty)}")
            for name, want in empty.items():
                got = slots[name]
                if not isinstance(got, Tensor) or got.shape != want.shape:
                    shape = list(got.shape) if isinstance(got, Tensor) else type(got).__name__
                    raise ValueError(f"memory slot {name!r} is {shape}, not {list(want.shape)}")
                if not got.is_floating_point():
                    raise ValueError(f"memory slot {name!r} is {got.dtype}, not floating-point")
                if not torch.isfinite(got).all():
                    raise ValueError(f"memory slot {name!r} holds values that are not finite")
            if len(scenes) != b or len(frames) not in (0, b):
                raise ValueError(f"memory of {len(scenes)} scenes for {b} batch slots")
        self._slots, self._scenes, self._frames = slots, scenes, frames

    def _empty(self, b: int, device: torch.device) -> dict[str, Tensor]:
        m = self.size
        f64 = torch.float64
        return {
            "x": torch.zeros(b, m, self.dim, device=device),
            "ref": torch.zeros(b, m, 3, dtype=f64, device=device),
            "velocity": torch.zeros(b, m, 2, dtype=f64, device=device),
            "time": torch.zeros(b, m, dtype=f64, device=device),
            "score": torch.zeros(b, m, device=device),
            "valid": torch.zeros(b, m, device=device),
        }


class MotionNorm(nn.Module):
    """Memory embeddings modulated by their motion (StreamPETR's motion-aware layer norm).

    `LN(x) * (1 + gamma(m)) + beta(m)` with `m = [vx, vy, dt]`; gamma and beta start at zero,
    so an untrained layer is a plain layer norm.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.modulation = nn.Linear(3, 2 * dim)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def forward(self, memory: MemoryState) -> Tensor:
        """Modulated embeddings `[B, M, D]`; empty slots stay zero."""
        motion = torch.cat([memory.velocity, memory.dt.unsqueeze(-1)], -1)
        gamma, beta = self.modulation(motion).chunk(2, -1)
        out = self.norm(memory.x) * (1 + gamma) + beta
        return out * memory.valid.unsqueeze(-1).to(out.dtype)


__all__ = ["MemoryState", "MotionNorm", "QueryMemory", "to_ego", "to_global"]

"""The temporal query memory: ego-motion compensation, FIFO order, top-K, scene resets."""

from __future__ import annotations

import math

import torch

from sparsekit.model.memory import MemoryState, MotionNorm, QueryMemory


def pose(x: float, y: float, yaw: float) -> torch.Tensor:
    """Global-from-ego pose `[1, 4, 4]` of an ego at (x, y) heading `yaw`."""
    p = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    p[:2, :2] = torch.tensor([[c, -s], [s, c]])
    p[:2, 3] = torch.tensor([x, y])
    return p.unsqueeze(0)


def frame(t: float, ego: torch.Tensor, index: int, scene: str = "a") -> dict:
    return {"ego_pose": ego, "timestamp": torch.tensor([t], dtype=torch.float64),
            "scene": [scene], "frame": torch.tensor([index])}  # fmt: skip


def push_one(memory: QueryMemory, batch: dict, ref, velocity, score: float = 5.0) -> None:
    x = torch.ones(1, 1, memory.dim)
    logits = torch.full((1, 1, 10), -5.0)
    logits[0, 0, 3] = score
    memory.push(x, torch.tensor([[ref]]), torch.tensor([[velocity]]), logits, batch)


def test_reference_points_follow_ego_motion_and_their_own_velocity_exactly() -> None:
    memory = QueryMemory(dim=4, top_k=1, frames=1)
    first = frame(0.0, pose(0.0, 0.0, 0.0), 0)
    memory.read(first)
    push_one(memory, first, [10.0, 0.0, 1.0], [1.0, 0.0])
    # Half a second later the ego has driven 5 m forward and turned left by 90 degrees.
    state = memory.read(frame(0.5, pose(5.0, 0.0, math.pi / 2), 1))
    # Global point: (10 + 1 * 0.5, 0, 1) = (10.5, 0, 1); relative to the ego (5.5, 0) ahead in
    # global x, which for an ego facing global +y is 5.5 m to its right: ego (0, -5.5).
    assert torch.allclose(state.ref[0, 0], torch.tensor([0.0, -5.5, 1.0]), atol=1e-6)
    assert torch.allclose(state.velocity[0, 0], torch.tensor([0.0, -1.0]), atol=1e-6)
    assert math.isclose(float(state.dt[0, 0]), 0.5)
    assert bool(state.valid[0, 0])


def test_a_new_scene_empties_the_memory() -> None:
    memory = QueryMemory(dim=4, top_k=1, frames=2)
    first = frame(0.0, pose(0.0, 0.0, 0.0), 0)
    memory.read(first)
    push_one(memory, first, [10.0, 0.0, 0.0], [0.0, 0.0])
    state = memory.read(frame(0.5, pose(0.0, 0.0, 0.0), 1, scene="b"))
    assert not state.valid.any()
    assert torch.equal(state.x, torch.zeros_like(state.x))


def test_frame_zero_empties_the_memory_even_in_the_same_scene() -> None:
    memory = QueryMemory(dim=4, top_k=1, frames=2)
    first = frame(0.0, pose(0.0, 0.0, 0.0), 0)
    memory.read(first)
    push_one(memory, first, [10.0, 0.0, 0.0], [0.0, 0.0])
    assert memory.read(frame(0.5, pose(0.0, 0.0, 0.0), 1)).valid[0, 0]
    assert not memory.read(frame(1.0, pose(0.0, 0.0, 0.0), 0)).valid.any()


def test_a_gap_in_the_frames_of_one_scene_empties_the_memory() -> None:
    memory = QueryMemory(dim=4, top_k=1, frames=2)
    first = frame(0.0, pose(0.0, 0.0, 0.0), 4)
    memory.read(first)
    push_one(memory, first, [10.0, 0.0, 0.0], [0.0, 0.0])
    assert not memory.read(frame(2.0, pose(0.0, 0.0, 0.0), 8)).valid.any()
    # ... and the memory restored from a checkpoint knows where the slot was.
    memory.read(first)
    push_one(memory, first, [10.0, 0.0, 0.0], [0.0, 0.0])
    restored = QueryMemory(dim=4, top_k=1, frames=2)
    restored.load_state_dict(memory.state_dict())
    assert restored.read(frame(0.5, pose(0.0, 0.0, 0.0), 5)).valid[0, 0]


def test_fifo_keeps_the_newest_frames_first() -> None:
    memory = QueryMemory(dim=4, top_k=1, frames=2)
    for i in range(3):
        batch = frame(float(i), pose(0.0, 0.0, 0.0), i)
        memory.read(batch)
        push_one(memory, batch, [float(10 + i), 0.0, 0.0], [0.0, 0.0])
    state = memory.read(frame(3.0, pose(0.0, 0.0, 0.0), 3))
    assert state.ref[0, :, 0].tolist() == [12.0, 11.0]
    assert state.dt[0].tolist() == [1.0, 2.0]


def test_push_keeps_the_queries_with_the_highest_class_score() -> None:
    memory = QueryMemory(dim=2, top_k=2, frames=1)
    batch = frame(0.0, pose(0.0, 0.0, 0.0), 0)
    memory.read(batch)
    x = torch.arange(4.0).view(1, 4, 1).expand(1, 4, 2)
    logits = torch.tensor([[[0.0, -9.0], [-9.0, 3.0], [-1.0, -9.0], [-9.0, 2.0]]])
    memory.push(x, torch.zeros(1, 4, 3), torch.zeros(1, 4, 2), logits, batch)
    state = memory.read(frame(0.5, pose(0.0, 0.0, 0.0), 1))
    assert state.x[0, :, 0].tolist() == [1.0, 3.0]
    assert torch.allclose(state.score[0], torch.sigmoid(torch.tensor([3.0, 2.0])))


def test_motion_norm_starts_as_a_layer_norm_and_zeroes_empty_slots() -> None:
    torch.manual_seed(0)
    state = MemoryState(
        x=torch.randn(1, 2, 8), ref=torch.zeros(1, 2, 3), velocity=torch.randn(1, 2, 2),
        dt=torch.ones(1, 2), score=torch.ones(1, 2), valid=torch.tensor([[True, False]]),
    )  # fmt: skip
    out = MotionNorm(8)(state)
    assert torch.allclose(out[0, 0], torch.layer_norm(state.x[0, 0], (8,)), atol=1e-6)
    assert torch.equal(out[0, 1], torch.zeros(8))


def test_state_dict_round_trips_the_contents() -> None:
    memory = QueryMemory(dim=4, top_k=1, frames=2)
    first = frame(0.0, pose(1.0, 2.0, 0.3), 0)
    memory.read(first)
    push_one(memory, first, [10.0, 0.0, 0.0], [1.0, 0.0])
    copy = QueryMemory(dim=4, top_k=1, frames=2)
    copy.load_state_dict(memory.state_dict())
    later = frame(0.5, pose(2.0, 2.0, 0.3), 1)
    a, b = memory.read(later), copy.read(later)
    assert torch.equal(a.ref, b.ref) and torch.equal(a.valid, b.valid)

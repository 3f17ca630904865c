"""The simulated world: deterministic, all ten classes, nuScenes-like sizes and attributes."""

from __future__ import annotations

import numpy as np

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.data.world import CLASS_SIZES, simulate_world

ALLOWED = {
    "car": {"vehicle.moving", "vehicle.stopped", "vehicle.parked"},
    "pedestrian": {"pedestrian.moving", "pedestrian.standing"},
    "bicycle": {"cycle.with_rider", "cycle.without_rider"},
    "traffic_cone": {""},
    "barrier": {""},
}


def test_world_is_deterministic_from_its_seed():
    a = simulate_world(np.random.default_rng(11), 8)
    b = simulate_world(np.random.default_rng(11), 8)
    assert len(a.agents) == len(b.agents)
    np.testing.assert_array_equal(a.ego_xy, b.ego_xy)
    for x, y in zip(a.agents, b.agents, strict=True):
        np.testing.assert_array_equal(x.xy, y.xy)
        assert x.label == y.label


def test_world_has_every_class_across_a_few_scenes():
    seen = set()
    for seed in range(8):
        seen |= {a.name for a in simulate_world(np.random.default_rng(seed), 8).agents}
    assert seen == set(DETECTION_CLASSES)


def test_agent_sizes_are_near_the_class_means_and_attributes_valid():
    for seed in range(4):
        for agent in simulate_world(np.random.default_rng(seed), 8).agents:
            mean = np.array(CLASS_SIZES[agent.name])
            assert np.all(agent.size > 0.6 * mean) and np.all(agent.size < 1.15 * mean)
            attr = agent.attribute(0)
            assert attr in ALLOWED.get(agent.name, {attr}), (agent.name, attr)


def test_world_covers_keyframes_plus_future_on_a_20hz_grid():
    world = simulate_world(np.random.default_rng(0), 5)
    assert world.times.shape == (41,)
    assert np.isclose(world.times[10], 0.5)
    assert all(a.xy.shape == (41, 2) for a in world.agents)

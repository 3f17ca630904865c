"""The sparsity vocabulary: streams, sites, scorers, routers, buffers, schedules, strategies."""

from sparsekit.sparsity.buffers import DropBuffer, MergeBuffer, StoreBuffer
from sparsekit.sparsity.interfaces import Buffer, Router, Schedule, Scorer
from sparsekit.sparsity.plan import SparseConfig, StreamPlan, plan_schedule
from sparsekit.sparsity.routers import GumbelTopKRouter, RandomRouter, TopKRouter, WindowTopKRouter
from sparsekit.sparsity.schedules import (
    ExplicitSchedule,
    GeometricSchedule,
    KeepSchedule,
    QuadraticSchedule,
    Warmup,
    mean_keep_ratio,
)
from sparsekit.sparsity.site import AttentionTaps, DetectorSpec, SiteContext, SparsityState
from sparsekit.sparsity.strategy import ComposedStrategy, Strategy, StrategyConfig, StreamPolicy
from sparsekit.sparsity.stream import KEY_POLICY, Routing, Scores, Stream

__all__ = [
    "KEY_POLICY",
    "AttentionTaps",
    "Buffer",
    "ComposedStrategy",
    "DetectorSpec",
    "DropBuffer",
    "ExplicitSchedule",
    "GeometricSchedule",
    "GumbelTopKRouter",
    "KeepSchedule",
    "MergeBuffer",
    "QuadraticSchedule",
    "RandomRouter",
    "Router",
    "Routing",
    "Schedule",
    "Scorer",
    "Scores",
    "SiteContext",
    "SparseConfig",
    "SparsityState",
    "StoreBuffer",
    "Strategy",
    "StrategyConfig",
    "Stream",
    "StreamPlan",
    "StreamPolicy",
    "TopKRouter",
    "Warmup",
    "WindowTopKRouter",
    "mean_keep_ratio",
    "plan_schedule",
]

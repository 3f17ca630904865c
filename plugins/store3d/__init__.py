"""SToRe3D: joint token/query sparsity with store-reactivate buffers, supervised by relevance."""

from .config import LKR_TABLES, SToRe3DConfig, table_plan
from .strategy import SToRe3DStrategy

__all__ = ["LKR_TABLES", "SToRe3DConfig", "SToRe3DStrategy", "table_plan"]

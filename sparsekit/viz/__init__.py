"""Pictures of sparsity: which tokens and queries each stage keeps, stores and reactivates."""

from sparsekit.viz.record import PassRecord, RecordingStrategy, SiteRecord
from sparsekit.viz.stages import CATEGORY_NAMES, DROPPED, KEPT, REACTIVATED, STORED, categories

__all__ = [
    "CATEGORY_NAMES",
    "DROPPED",
    "KEPT",
    "PassRecord",
    "REACTIVATED",
    "RecordingStrategy",
    "STORED",
    "SiteRecord",
    "categories",
]

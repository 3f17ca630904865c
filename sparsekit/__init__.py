"""sparsekit: token and query sparsity for multi-view 3D object detectors."""

__version__ = "0.1.0"


def __getattr__(name: str):
    # `sparsekit.corridor_distance` without importing the evaluation code at start-up.
    if name == "corridor_distance":
        from sparsekit.eval.corridor import corridor_distance

        return corridor_distance
    raise AttributeError(f"module 'sparsekit' has no attribute {name!r}")

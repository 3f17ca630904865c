"""sparsekit: token and query sparsity for multi-view 3D object detectors."""

__version__ = "0.1.0"

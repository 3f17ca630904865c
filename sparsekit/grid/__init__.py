"""Ablation grids: explicit rows crossed with seeds, run resumably, tabulated and plotted."""

from sparsekit.grid.expand import Grid, Run, load_grid
from sparsekit.grid.spec import GridSpec

__all__ = ["Grid", "GridSpec", "Run", "load_grid"]

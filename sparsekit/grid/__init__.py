"""Ablation grids: explicit rows crossed with seeds, run resumably, tabulated and plotted."""

from sparsekit.grid.spec import Grid, GridSpec, Run, load_grid

__all__ = ["Grid", "GridSpec", "Run", "load_grid"]

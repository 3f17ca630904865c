"""Data: the synthetic driving world, the nuScenes reader, multi-view batches."""

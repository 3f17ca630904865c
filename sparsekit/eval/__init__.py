"""Evaluation: nuScenes detection metrics and nuScenes-R relevance."""

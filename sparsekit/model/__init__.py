"""The shared detector: sparse-aware ViT, feature pyramid, DETR3D-style decoder, memory."""

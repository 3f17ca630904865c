"""SToRe3D: joint token/query sparsity with store-reactivate buffers."""

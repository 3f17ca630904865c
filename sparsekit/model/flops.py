"""FLOP counting that sees attention on the CPU.

`torch.utils.flop_counter.FlopCounterMode` knows formulas for the CUDA SDPA kernels but not for
the fused CPU kernel `aten._scaled_dot_product_flash_attention_for_cpu` that
`F.scaled_dot_product_attention` dispatches to here, so it counts attention as zero and the
quadratic saving of token sparsity vanishes from FLOP ratios. `count_flops` registers the
standard formulas for that kernel and its backward (two matrix products forward; five back, as
the kernel recomputes the scores; each `2 * rows * inner * cols`) before counting. Masked
(padding) keys count like real ones: the kernel computes them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch.utils.flop_counter import (
    FlopCounterMode,
    flop_registry,
    register_flop_formula,
    sdpa_backward_flop_count,
    sdpa_flop_count,
)

_CPU_FORWARD = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu
_CPU_BACKWARD = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward


def _cpu_attention_forward(query, key, value, *args: Any, out_shape=None, **kwargs: Any) -> int:
    """FLOPs of the CPU kernel's forward: `q @ k^T` and `softmax @ v`."""
    return sdpa_flop_count(query, key, value)


def _cpu_attention_backward(grad_out, query, key, value, *args: Any, out_shape=None, **kw) -> int:
    """FLOPs of the CPU kernel's backward: scores recomputed, then four gradient products."""
    return sdpa_backward_flop_count(grad_out, query, key, value)


def register_cpu_attention_flops() -> None:
    """Teach `FlopCounterMode` the CPU SDPA kernel; does nothing if torch already knows it."""
    if _CPU_FORWARD not in flop_registry:
        register_flop_formula(_CPU_FORWARD)(_cpu_attention_forward)
    if _CPU_BACKWARD not in flop_registry:
        register_flop_formula(_CPU_BACKWARD)(_cpu_attention_backward)


def count_flops(fn: Callable[[], object]) -> int:
    """Total FLOPs (multiply and add counted separately) of calling `fn()`, attention included."""
    register_cpu_attention_flops()
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


__all__ = ["count_flops", "register_cpu_attention_flops"]

"""FLOP counting that sees every op pcreg's layers run on the CPU.

``torch.utils.flop_counter.FlopCounterMode`` counts matrix products exactly (2 FLOPs per multiply-add)
but misses CPU fused attention (``aten._scaled_dot_product_flash_attention_for_cpu``) and any op it has
no formula for. :func:`count_flops` adds a formula for CPU attention; the selective scan registers its own
formula (:func:`pcreg.nn.scan.scan_flops`: ``9·B·D·L·N + 3·B·D·L``, exp counted as one FLOP).
Elementwise work outside these (softmax, norms, activations) is not counted, as in FlopCounterMode.
"""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch.utils.flop_counter import FlopCounterMode

__all__ = ["attention_flops", "count_flops"]


def attention_flops(batch: int, heads: int, queries: int, keys: int, head_dim: int, value_dim: int | None = None) -> int:
    """FLOPs of softmax attention: ``Q K^T`` and ``P V``, ``2·B·H·N·M·(D + Dv)``.

    Examples:
        >>> attention_flops(1, 4, 128, 128, 32)
        8388608
    """
    value_dim = head_dim if value_dim is None else value_dim
    return 2 * batch * heads * queries * keys * (head_dim + value_dim)


def _cpu_sdpa_flops(query_shape, key_shape, value_shape, *args: Any, out_shape=None, **kwargs: Any) -> int:
    b, h, n, d = query_shape
    m = key_shape[-2]
    return attention_flops(b, h, n, m, d, value_shape[-1])


def count_flops(fn: Callable[[], Any]) -> tuple[int, dict[str, int]]:
    """Run ``fn()`` under FlopCounterMode (with CPU attention counted) and return (total, per-op counts).

    Examples:
        >>> import torch
        >>> q = torch.randn(1, 4, 128, 32)
        >>> total, _ = count_flops(lambda: torch.nn.functional.scaled_dot_product_attention(q, q, q))
        >>> total
        8388608
    """
    mapping = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_sdpa_flops}
    with FlopCounterMode(display=False, custom_mapping=mapping) as counter:
        fn()
    per_op = {str(op): int(v) for op, v in counter.get_flop_counts().get("Global", {}).items()}
    return int(counter.get_total_flops()), per_op

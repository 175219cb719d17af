"""Which implementation an operator with a compiled CPU kernel runs (STYLE.md 18).

``"numba"``: the Numba kernel (CPU tensors that need no gradient); ``"torch"``: the PyTorch
reference (any device, differentiable); ``"auto"``: ``"numba"`` where it applies and Numba
imports, else ``"torch"``.
"""

from __future__ import annotations

import torch

from crfstereo.errors import InputError

ENGINES = ("auto", "numba", "torch")


def resolve_engine(engine: str, *tensors: torch.Tensor, what: str) -> str:
    """``"numba"`` or ``"torch"`` for ``engine`` on ``tensors`` (the operator's inputs).

    Raises:
        InputError: an unknown engine, or ``"numba"`` for a CUDA tensor or one that needs
            gradients.
    """
    if engine not in ENGINES:
        raise InputError(f"expected engine in {ENGINES} for {what}, got {engine!r}")
    on_cpu = all(tensor.device.type == "cpu" for tensor in tensors)
    needs_grad = torch.is_grad_enabled() and any(tensor.requires_grad for tensor in tensors)
    applies = on_cpu and not needs_grad
    if engine == "auto":
        from crfstereo.runtime import numba_available

        return "numba" if applies and numba_available() else "torch"
    if engine == "numba" and not applies:
        reason = "a CUDA tensor" if not on_cpu else "a tensor that needs gradients"
        raise InputError(
            f"engine 'numba' of {what} runs CPU tensors without gradients, got {reason}; fix by "
            "passing engine='torch' (or 'auto')"
        )
    return engine

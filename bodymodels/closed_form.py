"""When the body model's hand-written gradients (``torch.autograd.Function``\\ s) may be used.

``bodymodels.rotations._Rodrigues`` and ``bodymodels.lbs._ForwardKinematics`` compute the
backward pass of Rodrigues' formula and of forward kinematics in closed form: the fit
evaluates both every iteration, and their autograd graphs cost more than the arithmetic.
They implement reverse mode only, so every other way of differentiating (forward-mode AD,
``torch.func`` transforms) takes the plain autograd reference, which gives the same values.
"""

from __future__ import annotations

import torch
from torch.autograd import forward_ad

__all__ = ["closed_form_applies"]


def closed_form_applies(*tensors: torch.Tensor) -> bool:
    """True when a reverse-mode backward through ``tensors`` is being recorded by plain
    autograd: grad mode on, some tensor requires grad, no forward-mode AD level open and no
    tensor wrapped by a ``torch.func`` transform (``grad``, ``jacrev``, ``vmap``, ...)."""
    if not torch.is_grad_enabled() or not any(t.requires_grad for t in tensors):
        return False
    if forward_ad._current_level >= 0:
        return False
    return not any(torch._C._functorch.is_functorch_wrapped_tensor(t) for t in tensors)

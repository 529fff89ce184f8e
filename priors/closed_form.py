"""Shared guard of the priors' closed-form gradients (``torch.autograd.Function``\\ s).

The per-iteration prior energies (``priors.ear_carriage._EarEnergy``,
``priors.anatomical_limits._MatrixLimitEnergy``, ``priors.gaussian._FirstClassNLL``) compute
their gradient in the forward pass and hand it back scaled in the backward. That gradient is a
constant to autograd, so a second derivative through it (``create_graph=True``: Hessians,
gradient penalties) would silently leave the energy's curvature out. :func:`first_order_only`
turns that into an error.
"""

from __future__ import annotations

import torch

__all__ = ["first_order_only"]


def first_order_only(name: str, reference: str) -> None:
    """Raise if a backward pass is building a graph (``create_graph=True``): ``name``'s
    closed-form gradient has no second derivative; ``reference`` names the same energy by
    plain autograd. Call it at the top of ``backward``."""
    if torch.is_grad_enabled():
        raise RuntimeError(
            f"{name} computes its gradient in closed form and has no second derivative; "
            f"differentiate {reference} (the same energy by autograd) instead"
        )

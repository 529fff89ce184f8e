"""Shared guard of the priors' closed-form gradients (``torch.autograd.Function``\\ s).

The per-iteration prior energies (``priors.ear_carriage._EarEnergy``,
``priors.anatomical_limits._MatrixLimitEnergy`` and, through :func:`energy_with_gradient`, the
Gaussian banks' and the product pose prior's) compute their gradient in the forward pass and
hand it back scaled in the backward. That gradient is a
constant to autograd, so a second derivative through it (``create_graph=True``: Hessians,
gradient penalties) would silently leave the energy's curvature out. :func:`first_order_only`
turns that into an error.
"""

from __future__ import annotations

import torch

__all__ = ["energy_with_gradient", "first_order_only"]


def first_order_only(name: str, reference: str) -> None:
    """Raise if a backward pass is building a graph (``create_graph=True``): ``name``'s
    closed-form gradient has no second derivative; ``reference`` names the same energy by
    plain autograd. Call it at the top of ``backward``."""
    if torch.is_grad_enabled():
        raise RuntimeError(
            f"{name} computes its gradient in closed form and has no second derivative; "
            f"differentiate {reference} (the same energy by autograd) instead"
        )


def energy_with_gradient(x: torch.Tensor, value_and_grad, name: str, reference: str):
    """(B,) energy of ``x`` (B,...) whose gradient is computed with it, without a graph:
    ``value_and_grad(x) -> ((B,) value, gradient shaped like x)``, run under no-grad; the
    backward scales that gradient by the upstream (B,) one. ``name`` and ``reference`` are
    :func:`first_order_only`'s (a second derivative raises)."""
    return _PrecomputedGradient.apply(x, value_and_grad, name, reference)


class _PrecomputedGradient(torch.autograd.Function):
    """The node of :func:`energy_with_gradient`."""

    @staticmethod
    def forward(ctx, x, value_and_grad, name, reference):  # noqa: D102
        value, grad = value_and_grad(x)
        ctx.names = (name, reference)
        ctx.save_for_backward(grad)
        return value

    @staticmethod
    def backward(ctx, upstream):  # noqa: D102
        first_order_only(*ctx.names)
        (grad,) = ctx.saved_tensors
        return upstream.reshape(upstream.shape + (1,) * (grad.dim() - 1)) * grad, None, None, None

"""A batched Adam whose samples are independent problems.

Every parameter tensor has the batch as its leading dimension. Adam's update is elementwise,
so with a loss that is a sum of per-sample losses, sample ``b``'s trajectory depends only on
sample ``b``'s loss; the ``active`` mask additionally freezes samples that have converged or
failed, so they neither move nor cost anything but the shared forward pass.
"""

from __future__ import annotations

import torch

__all__ = ["BatchedAdam", "ConvergenceTracker"]


class BatchedAdam:
    """Adam (Kingma & Ba) over tensors of shape (B, ...), with per-sample masking.

    Args:
        params: leaf tensors with ``requires_grad`` and leading batch dimension ``B``.
        lrs: learning rate per tensor (same order).
        betas: Adam's moment decay rates.
        eps: denominator floor.
    """

    def __init__(
        self,
        params: list[torch.Tensor],
        lrs: list[float],
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        if len(params) != len(lrs):
            raise ValueError("one learning rate per parameter tensor is required")
        self.params = params
        self.lrs = lrs
        self.b1, self.b2 = betas
        self.eps = eps
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]
        b = params[0].shape[0]
        self.t = torch.zeros(b, dtype=params[0].dtype, device=params[0].device)

    @torch.no_grad()
    def step(self, active: torch.Tensor) -> None:
        """Apply one update to the samples where ``active`` (B,) bool is True."""
        self.t += active.to(self.t.dtype)
        t = self.t.clamp_min(1)
        c1 = 1 - self.b1**t
        c2 = 1 - self.b2**t
        for p, m, v, lr in zip(self.params, self.m, self.v, self.lrs, strict=True):
            if p.grad is None:
                continue
            shape = (-1,) + (1,) * (p.dim() - 1)
            a = active.view(shape)
            g = torch.nan_to_num(p.grad, nan=0.0, posinf=0.0, neginf=0.0)
            m.copy_(torch.where(a, self.b1 * m + (1 - self.b1) * g, m))
            v.copy_(torch.where(a, self.b2 * v + (1 - self.b2) * g * g, v))
            upd = lr * (m / c1.view(shape)) / ((v / c2.view(shape)).sqrt() + self.eps)
            p.sub_(torch.where(a, upd, torch.zeros_like(upd)))

    def zero_grad(self) -> None:
        """Reset gradients of all parameters."""
        for p in self.params:
            p.grad = None


class ConvergenceTracker:
    """Per-sample convergence: a sample converges when its loss improved by less than
    ``rel_tol`` (relative) over the last ``window`` iterations.

    Args:
        batch: ``B``.
        window: iterations between checks.
        rel_tol: relative improvement below which a sample counts as converged.
    """

    def __init__(self, batch: int, window: int = 10, rel_tol: float = 1e-4,
                 device: torch.device | str = "cpu") -> None:
        self.window = window
        self.rel_tol = rel_tol
        self.best = torch.full((batch,), float("inf"), dtype=torch.float64, device=device)
        self.last_check = torch.full((batch,), float("inf"), dtype=torch.float64, device=device)
        self.converged = torch.zeros(batch, dtype=torch.bool, device=device)
        self.iterations = torch.zeros(batch, dtype=torch.long, device=device)

    def update(self, it: int, loss: torch.Tensor, active: torch.Tensor) -> None:
        """Record per-sample ``loss`` (B,) at iteration ``it`` for the ``active`` samples."""
        loss = loss.detach().to(torch.float64)
        self.best = torch.where(active, torch.minimum(self.best, loss), self.best)
        self.iterations += active.long()
        if (it + 1) % self.window == 0:
            prev = self.last_check
            improved = (prev - self.best) > self.rel_tol * prev.abs().clamp_min(1e-12)
            newly = active & torch.isfinite(prev) & ~improved
            self.converged |= newly
            self.last_check = torch.where(active, self.best, self.last_check)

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

    The moments and step counts are kept per element, so a later stage can continue from an
    earlier stage's state (``state=``) while columns that were frozen start their own bias
    correction when they are freed.

    Args:
        params: leaf tensors with ``requires_grad`` and leading batch dimension ``B``.
        lrs: learning rate per tensor (same order): a float, or a tensor broadcastable to the
            trailing dimensions of its parameter (e.g. (P,) per column; 0 freezes a column).
        betas: Adam's moment decay rates.
        eps: denominator floor.
        state: optional ``[(m, v, t), ...]`` per tensor to continue from.
    """

    def __init__(
        self,
        params: list[torch.Tensor],
        lrs: list[float | torch.Tensor],
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        state: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] | None = None,
    ) -> None:
        if len(params) != len(lrs):
            raise ValueError("one learning rate per parameter tensor is required")
        self.params = params
        self.lrs = [torch.as_tensor(lr, dtype=p.dtype) for lr, p in zip(lrs, params, strict=True)]
        self.b1, self.b2 = betas
        self.eps = eps
        if state is None:
            state = [
                (torch.zeros_like(p), torch.zeros_like(p), torch.zeros_like(p)) for p in params
            ]
        self.state = [tuple(t.clone() for t in s) for s in state]
        self._free = [lr > 0 for lr in self.lrs]  # elements with a learning rate

    @torch.no_grad()
    def step(self, active: torch.Tensor) -> None:
        """Apply one update to the samples where ``active`` (B,) bool is True."""
        for p, (m, v, t), lr, free in zip(
            self.params, self.state, self.lrs, self._free, strict=True
        ):
            if p.grad is None:
                continue
            shape = (-1,) + (1,) * (p.dim() - 1)
            a = (active.view(shape) & free).to(p.dtype)  # 1 where this element moves
            g = torch.nan_to_num(p.grad, nan=0.0, posinf=0.0, neginf=0.0)
            t.add_(a)
            m.lerp_(g, a * (1 - self.b1))  # frozen elements: weight 0 keeps the moment
            v.lerp_(g * g, a * (1 - self.b2))
            tc = t.clamp_min(1)
            denom = (v / (1 - self.b2**tc)).sqrt_().add_(self.eps)
            p.addcdiv_(m / (1 - self.b1**tc) * (lr * a), denom, value=-1.0)

    def zero_grad(self) -> None:
        """Reset gradients of all parameters."""
        for p in self.params:
            p.grad = None


class ConvergenceTracker:
    """Per-sample convergence on windowed means: a sample converges when the mean of its loss
    over the last ``window`` iterations improved on the previous window's mean by less than
    ``rel_tol`` (relative). Window means are robust to Adam's small oscillations.

    Args:
        batch: ``B``.
        window: iterations per window.
        rel_tol: relative improvement below which a sample counts as converged.
    """

    def __init__(
        self,
        batch: int,
        window: int = 10,
        rel_tol: float = 1e-4,
        device: torch.device | str = "cpu",
    ) -> None:
        self.window = window
        self.rel_tol = rel_tol
        self.acc = torch.zeros(batch, dtype=torch.float64, device=device)
        self.prev = torch.full((batch,), float("inf"), dtype=torch.float64, device=device)
        self.converged = torch.zeros(batch, dtype=torch.bool, device=device)
        self.iterations = torch.zeros(batch, dtype=torch.long, device=device)

    def update(self, it: int, loss: torch.Tensor, active: torch.Tensor) -> None:
        """Record per-sample ``loss`` (B,) at iteration ``it`` for the ``active`` samples."""
        loss = loss.detach().to(torch.float64)
        self.acc = torch.where(active, self.acc + loss, self.acc)
        self.iterations += active.long()
        if (it + 1) % self.window == 0:
            mean = self.acc / self.window
            improved = (self.prev - mean) > self.rel_tol * mean.abs().clamp_min(1e-12)
            self.converged |= active & torch.isfinite(self.prev) & ~improved
            self.prev = torch.where(active, mean, self.prev)
            self.acc = torch.zeros_like(self.acc)

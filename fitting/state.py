"""The fitter's free variables and per-problem task data, as the stages pass them around.

:class:`FitState` packs the variables of ``N`` independent problems into one (N,P) tensor (one
optimiser over every problem); :func:`take_rows` selects problems of a task dict. Frames: the
camera frame (+X right, +Y down, +Z forward), metres and radians.
"""

from __future__ import annotations

import torch

from bodymodels.rotations import axis_angle_to_matrix

__all__ = ["FitState", "take_rows"]


class FitState:
    """Free variables of ``N`` problems, packed into one (N,P) tensor.

    Columns: root axis-angle correction (3), local body pose (3(J-1)), betas (S), image-plane
    translation (2), log depth (1), log focal (1). The root rotation is
    ``exp(root_aa) @ root_hyp`` with ``root_hyp`` the fixed starting orientation.
    """

    def __init__(
        self,
        root_hyp: torch.Tensor,
        x: torch.Tensor,
        sizes: dict[str, int],
        adam: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    ) -> None:
        self.root_hyp = root_hyp
        self.x = x
        self.sizes = sizes
        # optimiser moments (m, v, step count) per element, carried across stages
        self.adam = adam if adam is not None else tuple(torch.zeros_like(x) for _ in range(3))
        self.slices: dict[str, slice] = {}
        start = 0
        for name, n in sizes.items():
            self.slices[name] = slice(start, start + n)
            start += n

    @classmethod
    def pack(cls, root_hyp, root_aa, body_aa, betas, txy, log_tz, log_f) -> FitState:
        parts = {
            "root_aa": root_aa,
            "body_aa": body_aa.flatten(1),
            "betas": betas,
            "txy": txy,
            "log_tz": log_tz.reshape(-1, 1),
            "log_f": log_f.reshape(-1, 1),
        }
        sizes = {k: v.shape[1] for k, v in parts.items()}
        return cls(root_hyp, torch.cat(list(parts.values()), dim=1), sizes)

    def get(self, name: str) -> torch.Tensor:
        return self.x[:, self.slices[name]]

    @property
    def root_aa(self) -> torch.Tensor:
        return self.get("root_aa")

    @property
    def body_aa(self) -> torch.Tensor:
        return self.get("body_aa").reshape(self.x.shape[0], -1, 3)

    @property
    def betas(self) -> torch.Tensor:
        return self.get("betas")

    @property
    def focal(self) -> torch.Tensor:
        return self.get("log_f")[:, 0].exp()

    def set(self, name: str, value: torch.Tensor) -> None:
        x = self.x.detach().clone()
        x[:, self.slices[name]] = value.reshape(x.shape[0], -1)
        self.x = x

    def column_mask(self, names: tuple[str, ...]) -> torch.Tensor:
        """(P,) bool: the columns of the named variables."""
        m = torch.zeros(self.x.shape[1], dtype=torch.bool, device=self.x.device)
        for n in names:
            m[self.slices[n]] = True
        return m

    def index(self, idx) -> FitState:
        return FitState(
            self.root_hyp[idx].clone(),
            self.x[idx].detach().clone(),
            self.sizes,
            tuple(a[idx].clone() for a in self.adam),
        )

    def assign(self, idx, other: FitState) -> None:
        x, h = self.x.detach().clone(), self.root_hyp.clone()
        x[idx], h[idx] = other.x.detach(), other.root_hyp
        self.x, self.root_hyp = x, h
        adam = tuple(a.clone() for a in self.adam)
        for a, b in zip(adam, other.adam, strict=True):
            a[idx] = b
        self.adam = adam

    def reset_moments(self) -> None:
        """Forget optimiser moments (when the objective changes substantially)."""
        self.adam = tuple(torch.zeros_like(self.x) for _ in range(3))

    def rotations(self) -> torch.Tensor:
        """(N,J,3,3) local rotations, the root composed with its hypothesis (one Rodrigues
        call: the root and body columns are adjacent)."""
        n = self.x.shape[0]
        start, stop = self.slices["root_aa"].start, self.slices["body_aa"].stop
        rot = axis_angle_to_matrix(self.x[:, start:stop].reshape(n, -1, 3))
        return torch.cat([rot[:, :1] @ self.root_hyp[:, None], rot[:, 1:]], dim=1)

    def transl(self) -> torch.Tensor:
        return torch.cat([self.get("txy"), self.get("log_tz").exp()], dim=-1)


def take_rows(tg: dict, idx: torch.Tensor, n: int) -> dict:
    """The per-problem entries (tensors with ``n`` rows) of a task dict, rows ``idx``."""
    return {
        k: (v[idx] if torch.is_tensor(v) and v.dim() > 0 and v.shape[0] == n else v)
        for k, v in tg.items()
    }

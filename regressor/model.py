"""The DeMR regressor: shared ResNet features, class-specific batch normalisation (CSBN), an
SMPL-style human head, an SMAL-style quadruped head and a class head (BMVC 2021, Sec. 3).

Both mesh heads follow HMR's iterative error feedback: starting from mean parameters, each of
``ief_iters`` iterations feeds ``[f, theta]`` through two 1024-unit FC layers and adds the
predicted correction to ``theta = (6D rotations of all joints, betas, camera (s, tx, ty))``.
The root rotation is predicted in the camera frame of the crop (+X right, +Y down, +Z forward);
the camera is weak perspective (``fitting.camera.project_weak_perspective``): a camera-frame
point ``X`` lands at ``s * (X_xy + t)`` in the normalised crop frame ``[-1, 1]^2``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from bodymodels.model import BodyModel
from bodymodels.rotations import matrix_to_rot6d, rot6d_to_matrix
from fitting.camera import BODY_TO_CAMERA
from regressor.backbone import build_backbone

__all__ = [
    "ModelConfig",
    "CSBN",
    "MeshHead",
    "BranchOutput",
    "DeMROutput",
    "DeMRNet",
    "HUMAN_CLASS_NAMES",
    "is_human_class",
    "count_parameters",
]

#: class names served by the human (SMPL) branch; every other class uses the quadruped branch.
HUMAN_CLASS_NAMES = ("human", "person")


def is_human_class(name: str) -> bool:
    """True for the human class names (:data:`HUMAN_CLASS_NAMES`)."""
    return name.lower() in HUMAN_CLASS_NAMES


@dataclass
class ModelConfig:
    """Architecture of the DeMR regressor."""

    backbone: str = field(
        default="resnet50", metadata={"help": "feature extractor: resnet18, resnet34 or resnet50"}
    )
    width: int = field(default=64, metadata={"help": "backbone base width (64: standard ResNet)"})
    input_size: int = field(default=224, metadata={"help": "square input crop side, pixels"})
    class_names: tuple[str, ...] = field(
        default=("human", "dog", "horse", "cow"),
        metadata={
            "help": "classes of the class head; 'human' uses the SMPL branch, the rest "
            "the SMAL branch (names must be classes of the quadruped shape prior)"
        },
    )
    csbn: bool = field(
        default=True,
        metadata={
            "help": "class-specific batch normalisation in front of each branch (off: one shared "
            "BatchNorm1d for both branches, the paper's naive model)"
        },
    )
    ief_iters: int = field(default=3, metadata={"help": "iterative error feedback iterations"})
    head_hidden: int = field(default=1024, metadata={"help": "hidden units of the mesh heads"})
    dropout: float = field(default=0.5, metadata={"help": "dropout in the mesh heads"})
    human_model: str = field(
        default="builtin_human", metadata={"help": "human body model (bodymodels.load_model name)"}
    )
    quadruped_model: str = field(
        default="builtin_quadruped", metadata={"help": "quadruped body model name or path"}
    )


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


class CSBN(nn.Module):
    """Batch normalisation whose statistics come from the samples of one class only.

    In training, the batch mean/variance are computed over the samples with ``select`` True and
    also update the running statistics; they (and the affine) normalise *every* sample, so the
    branch behind it sees all samples normalised the way its own class is (the same
    normalisation is used at test time through the running statistics). With fewer than two
    selected samples the running statistics are used and not updated.

    Args:
        dim: feature size ``D``.
        momentum: running-statistics momentum (PyTorch convention).
        eps: variance epsilon.
    """

    def __init__(self, dim: int, momentum: float = 0.1, eps: float = 1e-5) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.bias = nn.Parameter(torch.zeros(dim))
        self.register_buffer("running_mean", torch.zeros(dim))
        self.register_buffer("running_var", torch.ones(dim))
        self.register_buffer("num_batches_tracked", torch.zeros((), dtype=torch.long))
        self.momentum = momentum
        self.eps = eps

    def forward(self, x: torch.Tensor, select: torch.Tensor | None = None) -> torch.Tensor:
        """(B,D) features, optional (B,) bool selecting the statistics' samples -> (B,D)."""
        if self.training:
            xs = x if select is None else x[select]
            if xs.shape[0] >= 2:
                mean = xs.mean(0)
                var = xs.var(0, unbiased=False)
                with torch.no_grad():
                    n = xs.shape[0]
                    m = self.momentum
                    self.running_mean.mul_(1 - m).add_(mean.detach() * m)
                    self.running_var.mul_(1 - m).add_(var.detach() * (m * n / (n - 1)))
                    self.num_batches_tracked += 1
            else:
                mean, var = self.running_mean, self.running_var
        else:
            mean, var = self.running_mean, self.running_var
        return (x - mean) * torch.rsqrt(var + self.eps) * self.weight + self.bias


@dataclass
class BranchOutput:
    """One mesh head's prediction for ``B`` crops.

    Attributes:
        rotmats: (B,J,3,3) local joint rotations; joint 0 is the root in the camera frame.
        betas: (B,S) shape coefficients.
        cam: (B,3) weak-perspective camera ``(s, tx, ty)``; ``tx, ty`` in metres.
    """

    rotmats: torch.Tensor
    betas: torch.Tensor
    cam: torch.Tensor


@dataclass
class DeMROutput:
    """Network output: both branches and the class logits (B,C)."""

    human: BranchOutput
    animal: BranchOutput
    logits: torch.Tensor
    features: torch.Tensor


class MeshHead(nn.Module):
    """HMR-style iterative regressor of (6D pose, betas, camera) from a feature vector.

    Args:
        feat_dim: ``D``.
        num_joints: ``J``.
        num_betas: ``S``.
        init_root: (3,3) mean root rotation (camera frame).
        init_scale: mean weak-perspective scale.
        hidden: hidden units.
        iters: IEF iterations.
        dropout: dropout probability.
    """

    def __init__(
        self,
        feat_dim: int,
        num_joints: int,
        num_betas: int,
        init_root: torch.Tensor,
        init_scale: float,
        hidden: int = 1024,
        iters: int = 3,
        dropout: float = 0.5,
    ) -> None:
        super().__init__()
        self.num_joints, self.num_betas, self.iters = num_joints, num_betas, iters
        npose = num_joints * 6
        rot = torch.eye(3).expand(num_joints, 3, 3).clone()
        rot[0] = init_root
        self.register_buffer("init_pose", matrix_to_rot6d(rot).reshape(-1))
        self.register_buffer("init_betas", torch.zeros(num_betas))
        self.register_buffer("init_cam", torch.tensor([init_scale, 0.0, 0.0]))
        dim = npose + num_betas + 3
        self.fc1 = nn.Linear(feat_dim + dim, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.drop = nn.Dropout(dropout)
        self.decpose = nn.Linear(hidden, npose)
        self.decshape = nn.Linear(hidden, num_betas)
        self.deccam = nn.Linear(hidden, 3)
        for dec in (self.decpose, self.decshape, self.deccam):
            nn.init.xavier_uniform_(dec.weight, gain=0.01)
            nn.init.zeros_(dec.bias)

    def forward(self, f: torch.Tensor) -> BranchOutput:
        """(B,D) features -> :class:`BranchOutput`."""
        b = f.shape[0]
        pose = self.init_pose.expand(b, -1)
        betas = self.init_betas.expand(b, -1)
        cam = self.init_cam.expand(b, -1)
        for _ in range(self.iters):
            x = torch.cat([f, pose, betas, cam], dim=1)
            x = self.drop(torch.relu(self.fc1(x)))
            x = self.drop(torch.relu(self.fc2(x)))
            pose = pose + self.decpose(x)
            betas = betas + self.decshape(x)
            cam = cam + self.deccam(x)
        rotmats = rot6d_to_matrix(pose.reshape(b, self.num_joints, 6))
        return BranchOutput(rotmats, betas, cam)


def _mean_scale(model: BodyModel) -> float:
    """Weak-perspective scale that makes the mean body fill ~80% of the crop."""
    v = model.v_template.detach().double()
    extent = float((v.amax(0) - v.amin(0))[:2].max())
    return 1.6 / max(extent, 1e-3)


class DeMRNet(nn.Module):
    """The DeMR multi-task network.

    Args:
        cfg: architecture.
        human: the human body model (defines ``J_h``, ``S_h``).
        animal: the quadruped body model.
    """

    def __init__(self, cfg: ModelConfig, human: BodyModel, animal: BodyModel) -> None:
        super().__init__()
        self.cfg = cfg
        self.backbone = build_backbone(cfg.backbone, cfg.width)
        d = self.backbone.feature_dim
        if cfg.csbn:
            self.bn_human = CSBN(d)
            self.bn_animal = CSBN(d)
        else:
            self.bn_shared = CSBN(d)
        root = BODY_TO_CAMERA.float()
        self.human_head = MeshHead(
            d,
            human.num_joints,
            human.num_betas,
            root,
            _mean_scale(human),
            cfg.head_hidden,
            cfg.ief_iters,
            cfg.dropout,
        )
        self.animal_head = MeshHead(
            d,
            animal.num_joints,
            animal.num_betas,
            root,
            _mean_scale(animal),
            cfg.head_hidden,
            cfg.ief_iters,
            cfg.dropout,
        )
        self.class_head = nn.Linear(d, len(cfg.class_names))
        self.register_buffer(
            "human_class_mask", torch.tensor([is_human_class(c) for c in cfg.class_names])
        )
        self.register_buffer("pixel_mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("pixel_std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def forward(self, images: torch.Tensor, is_human: torch.Tensor | None = None) -> DeMROutput:
        """Run both branches and the classifier.

        Args:
            images: (B,3,H,W) RGB in [0, 1] (normalised inside).
            is_human: (B,) bool ground-truth human indicator (training: selects the CSBN
                statistics; ignored in eval mode and without CSBN).

        Returns:
            :class:`DeMROutput`.
        """
        x = (images - self.pixel_mean) / self.pixel_std
        f = self.backbone(x)
        if self.cfg.csbn:
            sel_h = None if is_human is None else is_human.bool()
            sel_a = None if is_human is None else ~is_human.bool()
            fh, fa = self.bn_human(f, sel_h), self.bn_animal(f, sel_a)
        else:
            fh = fa = self.bn_shared(f)
        return DeMROutput(self.human_head(fh), self.animal_head(fa), self.class_head(f), f)

    def human_probability(self, logits: torch.Tensor) -> torch.Tensor:
        """(B,C) logits -> (B,) probability of a human class."""
        p = logits.softmax(-1)
        return (p * self.human_class_mask.to(p.dtype)).sum(-1)

"""Compact ResNet feature extractors (He et al. 2016), written here because torchvision is not
a dependency.

:func:`build_backbone` returns a network mapping ``(B, 3, H, W)`` images to ``(B, D)`` pooled
features (``D = 2048`` for ResNet-50 at full width, ``512`` for ResNet-18/34). ``width`` scales
every stage (64 is the standard ResNet; 32 halves the channels). Parameter names follow
torchvision's (``conv1``, ``bn1``, ``layer1.0.conv1`` ...), so a torchvision state dict loads
directly with :func:`load_backbone_weights` (its ``fc.*`` classifier is dropped).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

__all__ = [
    "BasicBlock",
    "Bottleneck",
    "ResNet",
    "RESNET_CONFIGS",
    "build_backbone",
    "load_backbone_weights",
]

log = logging.getLogger(__name__)


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with an identity (or 1x1 projection) shortcut."""

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(inplanes, planes * self.expansion, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + idt)


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3 (strided, as in torchvision's ResNet v1.5), 1x1 expand (x4)."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(inplanes, planes * self.expansion, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return self.relu(y + idt)


def _shortcut(inplanes: int, outplanes: int, stride: int) -> nn.Module | None:
    if stride == 1 and inplanes == outplanes:
        return None
    return nn.Sequential(
        nn.Conv2d(inplanes, outplanes, 1, stride, bias=False), nn.BatchNorm2d(outplanes)
    )


#: name -> (block, blocks per stage)
RESNET_CONFIGS: dict[str, tuple[type[nn.Module], tuple[int, int, int, int]]] = {
    "resnet18": (BasicBlock, (2, 2, 2, 2)),
    "resnet34": (BasicBlock, (3, 4, 6, 3)),
    "resnet50": (Bottleneck, (3, 4, 6, 3)),
}


class ResNet(nn.Module):
    """ResNet trunk with global average pooling (no classifier).

    Args:
        block: :class:`BasicBlock` or :class:`Bottleneck`.
        layers: blocks per stage.
        width: channels of the first stage (64 standard).

    Attributes:
        feature_dim: ``D``, the pooled feature size.
    """

    def __init__(self, block: type[nn.Module], layers: tuple[int, ...], width: int = 64) -> None:
        super().__init__()
        if width < 1:
            raise ValueError(f"width must be positive, got {width}")
        self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        inplanes = width
        for i, n in enumerate(layers):
            planes = width * 2**i
            blocks = []
            for k in range(n):
                blocks.append(block(inplanes, planes, 2 if (k == 0 and i > 0) else 1))
                inplanes = planes * block.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
        self.num_stages = len(layers)
        self.feature_dim = inplanes
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        for m in self.modules():  # zero-init the last BN of each residual branch
            if isinstance(m, Bottleneck):
                nn.init.zeros_(m.bn3.weight)
            elif isinstance(m, BasicBlock):
                nn.init.zeros_(m.bn2.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B,3,H,W) normalised RGB -> (B,D) features."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        for i in range(self.num_stages):
            x = getattr(self, f"layer{i + 1}")(x)
        return x.mean(dim=(2, 3))


def build_backbone(name: str = "resnet50", width: int = 64) -> ResNet:
    """A ResNet from :data:`RESNET_CONFIGS` (``"resnet18"``, ``"resnet34"``, ``"resnet50"``)."""
    if name not in RESNET_CONFIGS:
        raise ValueError(f"unknown backbone {name!r}; choose one of {sorted(RESNET_CONFIGS)}")
    block, layers = RESNET_CONFIGS[name]
    return ResNet(block, layers, width)


def load_backbone_weights(
    backbone: ResNet, source: str | Path | Mapping[str, torch.Tensor], strict: bool = True
) -> list[str]:
    """Load torchvision-style ResNet weights (a file path or a state dict) into ``backbone``.

    Accepts plain state dicts, ``{"state_dict": ...}`` / ``{"model": ...}`` wrappers and keys
    prefixed with ``module.``, ``backbone.`` or ``encoder.``; the ``fc.*`` classifier is ignored.

    Returns:
        Names of backbone parameters/buffers not found in ``source`` (empty when ``strict``).

    Raises:
        ValueError: shapes differ, or (``strict``) keys are missing.
    """
    if isinstance(source, str | Path):
        sd = torch.load(Path(source), map_location="cpu", weights_only=True)
    else:
        sd = source
    for key in ("state_dict", "model"):
        if isinstance(sd, Mapping) and key in sd and isinstance(sd[key], Mapping):
            sd = sd[key]
    mapped: dict[str, torch.Tensor] = {}
    for k, v in sd.items():
        for pre in ("module.", "backbone.", "encoder."):
            if k.startswith(pre):
                k = k[len(pre) :]
        if k.startswith("fc."):
            continue
        mapped[k] = v
    own = backbone.state_dict()
    for k, v in mapped.items():
        if k in own and tuple(own[k].shape) != tuple(v.shape):
            raise ValueError(
                f"backbone weight {k}: shape {tuple(v.shape)} does not match "
                f"{tuple(own[k].shape)} (wrong depth or width?)"
            )
    missing = [k for k in own if k not in mapped]
    if strict and missing:
        raise ValueError(f"backbone weights miss {len(missing)} entries, e.g. {missing[:3]}")
    unexpected = [k for k in mapped if k not in own]
    if unexpected:
        log.warning(
            "ignoring %d unexpected backbone keys, e.g. %s", len(unexpected), unexpected[:3]
        )
    backbone.load_state_dict({k: v for k, v in mapped.items() if k in own}, strict=False)
    return missing

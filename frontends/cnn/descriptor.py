"""The descriptor network of the CNN frontend (after Song, Patel, Ghaffari, RA-L 2022): a
Siamese network whose two branches share one GoogLeNet (Inception-v1) trunk, trained with a
contrastive loss so that images of nearby poses get nearby 128-D descriptors.

Trunk, as Inception-v1 with batch norm: 7x7/2 convolution, 3x3/2 max pooling, batch norm,
1x1 and 3x3 convolutions, batch norm, 3x3/2 max pooling, inception 3a, 3b, pooling, 4a-4e,
pooling, 5a, 5b (the standard widths, times ``width``), global average pooling, a 2048-wide fully
connected layer, dropout, and a linear 128-D descriptor. ``input_size`` and ``width`` are
configurable so the same network trains on a CPU at a small size and on a GPU at 224x224.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

#: Inception-v1 module widths: (1x1, 3x3 reduce, 3x3, 5x5 reduce, 5x5, pool projection).
INCEPTION = {
    "3a": (64, 96, 128, 16, 32, 32), "3b": (128, 128, 192, 32, 96, 64),
    "4a": (192, 96, 208, 16, 48, 64), "4b": (160, 112, 224, 24, 64, 64),
    "4c": (128, 128, 256, 24, 64, 64), "4d": (112, 144, 288, 32, 64, 64),
    "4e": (256, 160, 320, 32, 128, 128), "5a": (256, 160, 320, 32, 128, 128),
    "5b": (384, 192, 384, 48, 128, 128),
}


@dataclass(frozen=True)
class NetConfig:
    """``input_size``: (height, width) the images are resized to; ``width``: channel multiplier
    (1.0 is GoogLeNet's); ``fc``: the fully connected width (2048); ``dim``: descriptor size."""

    input_size: tuple[int, int] = (60, 80)
    width: float = 0.25
    fc: int = 2048
    dim: int = 128
    dropout: float = 0.4

    def to_dict(self) -> dict:
        d = asdict(self)
        d["input_size"] = list(self.input_size)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "NetConfig":
        d = dict(d)
        d["input_size"] = tuple(d["input_size"])
        return cls(**d)


def _c(n: int, w: float) -> int:
    return max(4, int(round(n * w)))


class ConvBN(nn.Sequential):
    def __init__(self, cin: int, cout: int, k: int, stride: int = 1) -> None:
        super().__init__(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class Inception(nn.Module):
    """Four branches concatenated: 1x1; 1x1 then 3x3; 1x1 then 5x5; 3x3 max pool then 1x1
    projection."""

    def __init__(self, cin: int, widths: tuple[int, ...], w: float) -> None:
        super().__init__()
        b1, r3, b3, r5, b5, bp = (_c(x, w) for x in widths)
        self.b1 = ConvBN(cin, b1, 1)
        self.b3 = nn.Sequential(ConvBN(cin, r3, 1), ConvBN(r3, b3, 3))
        self.b5 = nn.Sequential(ConvBN(cin, r5, 1), ConvBN(r5, b5, 5))
        self.bp = nn.Sequential(nn.MaxPool2d(3, 1, 1), ConvBN(cin, bp, 1))
        self.out_channels = b1 + b3 + b5 + bp

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.b1(x), self.b3(x), self.b5(x), self.bp(x)], 1)


class GoogLeNetDescriptor(nn.Module):
    """One branch: images (B, 3, H, W) in [0, 1] -> L2-normalized descriptors (B, dim)."""

    mean: torch.Tensor                       # registered buffers (ImageNet normalization)
    std: torch.Tensor

    def __init__(self, cfg: NetConfig = NetConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        layers: list[nn.Module] = [ConvBN(3, _c(64, w), 7, 2), nn.MaxPool2d(3, 2, 1),
                                   ConvBN(_c(64, w), _c(64, w), 1),
                                   ConvBN(_c(64, w), _c(192, w), 3), nn.MaxPool2d(3, 2, 1)]
        cin = _c(192, w)
        for name in ("3a", "3b", "pool", "4a", "4b", "4c", "4d", "4e", "pool", "5a", "5b"):
            if name == "pool":
                layers.append(nn.MaxPool2d(3, 2, 1))
                continue
            m = Inception(cin, INCEPTION[name], w)
            layers.append(m)
            cin = m.out_channels
        self.trunk = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(cin, cfg.fc), nn.ReLU(inplace=True),
                                  nn.Dropout(cfg.dropout), nn.Linear(cfg.fc, cfg.dim))
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = (x - self.mean) / self.std
        f = F.adaptive_avg_pool2d(self.trunk(x), 1)
        return F.normalize(self.head(f), dim=1)


class Siamese(nn.Module):
    """Two branches with shared weights: ``forward(a, b)`` returns both descriptors."""

    def __init__(self, cfg: NetConfig = NetConfig()) -> None:
        super().__init__()
        self.branch = GoogLeNetDescriptor(cfg)

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.branch(a), self.branch(b)


def contrastive_loss(da: torch.Tensor, db: torch.Tensor, similar: torch.Tensor,
                     margin: float = 1.0) -> torch.Tensor:
    """Hadsell-Chopra-LeCun: ``y d^2 + (1 - y) max(0, margin - d)^2``, averaged; ``d`` is the
    Euclidean distance of the descriptors, ``y = 1`` for a similar pair."""
    d = torch.linalg.vector_norm(da - db, dim=1)
    y = similar.to(d.dtype)
    return (y * d.pow(2) + (1 - y) * F.relu(margin - d).pow(2)).mean()


def preprocess(images: list[np.ndarray] | np.ndarray, size: tuple[int, int]) -> torch.Tensor:
    """RGB uint8 images (H, W, 3) -> a float tensor (B, 3, h, w) in [0, 1] at ``size`` (h, w)."""
    import cv2
    arr = np.stack([cv2.resize(im, (size[1], size[0]), interpolation=cv2.INTER_AREA)
                    for im in images]).astype(np.float32) / 255.0
    return torch.from_numpy(arr).permute(0, 3, 1, 2).contiguous()

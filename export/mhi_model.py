"""The small CNN over a motion-history image (training side; the edge runs its ONNX)."""

from __future__ import annotations

import torch
from torch import nn


class MhiCNN(nn.Module):
    """Three 3x3 conv blocks (``width``, 2x, 4x channels, each BatchNorm, ReLU, 2x2 max pool),
    a dense layer of 64 and a softmax over the classes: the paper's shape (a few conv layers and
    a 10-way softmax), kept small for two edge cores. Input ``(batch, 1, H, W)`` in [0, 1];
    H and W divisible by 8."""

    def __init__(self, n_classes: int, size: tuple[int, int], width: int = 16,
                 dropout: float = 0.3) -> None:
        super().__init__()
        w, h = size
        if w % 8 or h % 8:
            raise ValueError(f"MHI size {w}x{h}: both sides must be divisible by 8 (three 2x2 "
                             "poolings)")
        self.n_classes, self.size, self.width, self.dropout = n_classes, (w, h), width, dropout
        layers: list[nn.Module] = []
        c_in = 1
        for c in (width, 2 * width, 4 * width):
            layers += [nn.Conv2d(c_in, c, 3, padding=1, bias=False), nn.BatchNorm2d(c),
                       nn.ReLU(), nn.MaxPool2d(2)]
            c_in = c
        self.features = nn.Sequential(*layers)
        self.embed = nn.Sequential(nn.Flatten(), nn.Dropout(dropout),
                                   nn.Linear(c_in * (h // 8) * (w // 8), 64), nn.ReLU())
        self.head = nn.Linear(64, n_classes)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.embed(self.features(x)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.logits(x), dim=1)

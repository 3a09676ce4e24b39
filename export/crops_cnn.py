"""The static 2D-CNN on hand crops (the dynamic-3D-CNN paper's static branch), in PyTorch.

Training follows the paper's recipe as the starting point: Adam, learning rate 0.01, batch 32,
dropout 0.7 before the classifier, about 60 epochs (30 here, see ``CnnConfig.epochs``),
augmentation by multi-crop and rotation.
Here the multi-crop and rotation are new crop regions (``edge.crops.jitter_rect``) cut by the
run-time crop function itself, plus a mirror (a left hand shows the same finger count as a
right one). ``export.crops_train`` chooses among candidates by cross-validation inside the
training photos.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from edge.crops import CROP_SIZE, crop_hand, crop_tensor, jitter_rect
from edge.hands import RotatedRect

#: Augmented crops per training photo, drawn once before training (each epoch samples one).
AUGMENT_COPIES = 8
#: Multi-crop: centre shifted up to this fraction of the side; side scaled within this range.
#: The scale range covers the p10-p90 spread of run-time ROI side / box side (1.0-1.63 against
#: the 1.2 the boxes are cut at, ``python -m export.crops_data``).
AUGMENT_SHIFT = 0.08
AUGMENT_SCALE = (0.85, 1.35)
#: Rotation: the run-time ROI is turned to put the fingers up; on the training photos its
#: rotation spans -15..14 deg (p10-p90), so boxes (rotation 0) are turned within +-20 deg.
AUGMENT_ROTATION_DEG = 20.0


@dataclass(frozen=True)
class CnnConfig:
    lr: float = 0.01
    dropout: float = 0.7
    #: The paper's ~60 epochs halved: 887 photos x 8 crops make each epoch's photos new views,
    #: and on the shared 2-core machine an epoch takes ~5 s, 6 cross-validation runs plus the
    #: final one at 60 epochs would take most of an hour.
    epochs: int = 30
    batch: int = 32
    width: int = 16  # channels of the first conv block; doubled in each of the next two
    seed: int = 0

    def as_dict(self) -> dict[str, float | int]:
        return {"lr": self.lr, "dropout": self.dropout, "epochs": self.epochs,
                "batch": self.batch, "width": self.width, "seed": self.seed}


class HandCropCNN(nn.Module):
    """Three conv blocks (3x3 conv, batch norm, ReLU, 2x2 max pool), global average pooling,
    dropout and a linear layer: (n, 3, 64, 64) float in [0, 1] -> (n, classes) logits."""

    def __init__(self, n_classes: int, width: int = 16, dropout: float = 0.7) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for k in range(3):
            c_out = width * 2 ** k
            layers += [nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out),
                       nn.ReLU(inplace=True), nn.MaxPool2d(2)]
            c_in = c_out
        layers += [nn.Conv2d(c_in, c_in, 3, padding=1, bias=False), nn.BatchNorm2d(c_in),
                   nn.ReLU(inplace=True)]
        self.features = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Dropout(dropout),
                                  nn.Linear(c_in, n_classes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


class ProbsModel(nn.Module):
    """The exported graph: logits -> softmax probabilities (output ``probs``)."""

    def __init__(self, net: HandCropCNN) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.net(x), dim=1)


def augmented_crops(images: Sequence[Callable[[], np.ndarray]], rects: Sequence[RotatedRect],
                    copies: int, seed: int) -> np.ndarray:
    """``(n, copies, S, S, 3)`` uint8: copy 0 the crop itself, the rest jittered by shift,
    scale and rotation and mirrored at random, all through ``edge.crops.crop_hand``."""
    rng = np.random.default_rng(seed)
    out = np.empty((len(rects), copies, CROP_SIZE, CROP_SIZE, 3), np.uint8)
    for i, (load, rect) in enumerate(zip(images, rects, strict=True)):
        img = load()
        out[i, 0] = crop_hand(img, rect)
        for k in range(1, copies):
            r = jitter_rect(rect, tuple(rng.uniform(-AUGMENT_SHIFT, AUGMENT_SHIFT, 2)),
                            float(rng.uniform(*AUGMENT_SCALE)),
                            math.radians(rng.uniform(-AUGMENT_ROTATION_DEG,
                                                     AUGMENT_ROTATION_DEG)))
            c = crop_hand(img, r)
            out[i, k] = c[:, ::-1] if rng.random() < 0.5 else c
    return out


def train_cnn(crops: np.ndarray, y: np.ndarray, n_classes: int, cfg: CnnConfig,
              log: Callable[[str], None] = print) -> HandCropCNN:
    """Train on ``crops`` ``(n, copies, S, S, 3)``: each epoch takes one random copy of every
    photo. Deterministic for a seed (one torch thread). Blocks for about ``epochs`` x 1 s for
    ~700 photos on one core."""
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    net = HandCropCNN(n_classes, cfg.width, cfg.dropout)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    # Cosine decay to zero over the run: the paper's fixed 0.01 leaves the last epochs noisy.
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.epochs)
    yt = torch.as_tensor(y, dtype=torch.long)
    n = len(y)
    for epoch in range(cfg.epochs):
        net.train()
        pick = rng.integers(0, crops.shape[1], n)
        x = torch.from_numpy(crop_tensor(crops[np.arange(n), pick]))
        order = torch.from_numpy(rng.permutation(n))
        total = 0.0
        for s in range(0, n, cfg.batch):
            b = order[s: s + cfg.batch]
            if len(b) < 2:  # batch norm needs two samples
                continue
            opt.zero_grad()
            loss = nn.functional.cross_entropy(net(x[b]), yt[b])
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(b)
        sched.step()
        if (epoch + 1) % 20 == 0:
            log(f"    epoch {epoch + 1}/{cfg.epochs}: loss {total / n:.3f}")
    net.eval()
    return net


def predict_probs(net: HandCropCNN, crops: np.ndarray, batch: int = 256) -> np.ndarray:
    """``(n, S, S, 3)`` uint8 crops -> ``(n, classes)`` probabilities (PyTorch, eval mode)."""
    net.eval()
    out = []
    with torch.no_grad():
        for s in range(0, len(crops), batch):
            out.append(torch.softmax(net(torch.from_numpy(crop_tensor(crops[s: s + batch]))), 1))
    return torch.cat(out).numpy() if out else np.zeros((0, net.head[-1].out_features))


def export_onnx(net: HandCropCNN, path: str, input_name: str = "crop") -> None:
    """fp32 ONNX graph ``crop`` (batch, 3, 64, 64) -> ``probs`` (batch, classes)."""
    model = ProbsModel(net).eval()
    dummy = torch.zeros(1, 3, CROP_SIZE, CROP_SIZE)
    torch.onnx.export(model, (dummy,), path, input_names=[input_name], output_names=["probs"],
                      dynamic_axes={input_name: {0: "batch"}, "probs": {0: "batch"}},
                      opset_version=17, dynamo=False)

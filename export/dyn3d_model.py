"""The 3D-CNN + LSTM over a 20-frame clip (training side; the edge runs its ONNX).

The paper's structure, sized for two edge cores: Conv3D -> MaxPool3D -> per time step a
384-d unit-normalised vector -> LSTM -> dense -> softmax. The paper's 5.5 M parameters are
mostly a wide LSTM; here a 3x3x3 conv with stride 2 in space, a 2x2 pool, a second 3x3x3 conv
and a pool to a grid give 384 features per frame (24 x 4 x 4, 8 x 6 x 8 or 32 x 3 x 4;
the time axis is never pooled: the LSTM sees all 20 steps), and the LSTM is ``hidden`` wide.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

#: The per-step feature the paper feeds its LSTM.
STEP_FEATURES = 384
#: The last pool's grid (rows, columns) over the 12 x 16 map: finer grids place the hand more
#: precisely, coarser ones have more channels; each gives 384 values (channels x rows x cols).
GRIDS = ((3, 4), (4, 4), (6, 8))


class Dyn3dNet(nn.Module):
    """Input ``(batch, frames, H, W, 3)`` RGB in [0, 1] (the camera's layout; the transpose
    to channels-first is in the graph); output class probabilities. H, W = 48, 64."""

    def __init__(self, n_classes: int, width: int = 8, hidden: int = 64, frames: int = 20,
                 size: tuple[int, int] = (64, 48), dropout: float = 0.3,
                 grid: tuple[int, int] = (4, 4)) -> None:
        super().__init__()
        w, h = size
        if (w, h) != (64, 48):
            raise ValueError(f"clip size {w}x{h}: the per-step 384-d vector needs 64x48 "
                             "(the pools' 12 x 16 map)")
        grid = (int(grid[0]), int(grid[1]))
        if grid not in GRIDS:
            raise ValueError(f"grid {grid}: allowed {list(GRIDS)} (rows x columns dividing "
                             "the 12 x 16 map)")
        last = STEP_FEATURES // (grid[0] * grid[1])
        self.n_classes, self.width, self.hidden = n_classes, width, hidden
        self.frames, self.size, self.dropout, self.grid = frames, (w, h), dropout, grid
        self.features = nn.Sequential(
            nn.Conv3d(3, width, 3, stride=(1, 2, 2), padding=1, bias=False),  # 24 x 32
            nn.BatchNorm3d(width), nn.ReLU(),
            nn.MaxPool3d((1, 2, 2)),  # 12 x 16
            nn.Conv3d(width, last, 3, padding=1, bias=False),
            nn.BatchNorm3d(last), nn.ReLU(),
            nn.MaxPool3d((1, 12 // grid[0], 16 // grid[1])),  # to the grid
        )
        self.lstm = nn.LSTM(STEP_FEATURES, hidden, batch_first=True)
        self.drop = nn.Dropout(dropout)
        self.head = nn.Linear(hidden, n_classes)

    def steps(self, x: torch.Tensor) -> torch.Tensor:
        """``(batch, frames, 384)``: each frame's unit-normalised feature vector."""
        f = self.features(x.permute(0, 4, 1, 2, 3))  # (b, c, t, 4, 4)
        b, c, t = f.shape[:3]
        f = f.permute(0, 2, 1, 3, 4).reshape(b, t, c * f.shape[3] * f.shape[4])
        # x / sqrt(|x|^2 + eps): F.normalize's clamp exports as an Expand that onnxruntime's
        # symbolic shape inference (run before int8 quantisation) cannot follow.
        return f * torch.rsqrt((f * f).sum(2, keepdim=True) + 1e-12)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        out, _ = self.lstm(self.steps(x))
        return self.head(self.drop(out[:, -1]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.logits(x), dim=1)

    def architecture(self) -> dict[str, Any]:
        return {"n_classes": self.n_classes, "width": self.width, "hidden": self.hidden,
                "frames": self.frames, "size": list(self.size), "dropout": self.dropout,
                "grid": list(self.grid)}


def parameter_count(model: nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters()))


def flops(model: Dyn3dNet) -> dict[str, int]:
    """Multiply-adds x 2 of one clip, per layer kind, from the layers' real output shapes
    (forward hooks on one zero clip): convs, the LSTM (its four gates' matrix products over
    every step) and the dense layer. Elementwise work (ReLU, pooling, norm) is not counted."""
    counts = {"conv3d": 0, "lstm": 0, "dense": 0}

    def conv_hook(m: nn.Conv3d, _inp: Any, out: torch.Tensor) -> None:
        k = m.kernel_size[0] * m.kernel_size[1] * m.kernel_size[2]
        counts["conv3d"] += 2 * out.numel() * (m.in_channels // m.groups) * k

    def lstm_hook(m: nn.LSTM, inp: Any, out: Any) -> None:
        steps = inp[0].shape[1]
        counts["lstm"] += 2 * steps * 4 * m.hidden_size * (m.input_size + m.hidden_size)

    def dense_hook(m: nn.Linear, _inp: Any, out: torch.Tensor) -> None:
        counts["dense"] += 2 * out.numel() * m.in_features

    hooks = []
    for mod in model.modules():
        if isinstance(mod, nn.Conv3d):
            hooks.append(mod.register_forward_hook(conv_hook))
        elif isinstance(mod, nn.LSTM):
            hooks.append(mod.register_forward_hook(lstm_hook))
        elif isinstance(mod, nn.Linear):
            hooks.append(mod.register_forward_hook(dense_hook))
    was_training = model.training
    model.eval()
    w, h = model.size
    with torch.no_grad():
        model(torch.zeros(1, model.frames, h, w, 3))
    for hk in hooks:
        hk.remove()
    model.train(was_training)
    counts["total"] = sum(counts.values())
    return counts

"""The CRNN of the Myo paper: three 3x3 conv blocks (16, 32, 64) with 2x2 max pooling, a GRU
over the remaining time steps, dense layers and softmax.

Input is ``(batch, W, C)`` normalised EMG (time x electrodes); the network adds the image
channel itself so the ONNX input matches what ``edge.preprocess.network_input`` returns.
For 52x8 windows the feature map after three poolings is 6x1 (64 filters): the GRU sees six
time steps of 64 values. For 50x8 windows it is 6x1 as well.

One addition to the paper's network, ``feature_skip``: the log mean absolute value and log
waveform length of every channel (two of Hudgins' features, computed inside the graph) are
concatenated to the GRU state before the dense layers. On the validation people it made
the per-user embedding linearly separable enough for an LDA head to match the Hudgins LDA,
which the plain CRNN's embedding did not.
"""

from __future__ import annotations

import torch
from torch import nn


class CRNN(nn.Module):
    """Conv(16)-Pool-Conv(32)-Pool-Conv(64)-Pool, GRU(hidden), [+ log MAV, log WL],
    Dense(embedding), Dense(classes).

    ``forward`` returns ``(probabilities, embedding)``: the embedding (after the first dense
    layer) is what ``edge-calibrate`` fits a per-user head on.
    """

    def __init__(self, n_classes: int, window: int = 52, channels: int = 8, hidden: int = 64,
                 embedding: int = 64, dropout: float = 0.3, feature_skip: bool = False,
                 window_norm: bool = False) -> None:
        super().__init__()
        if window < 8 or channels < 8:
            raise ValueError(f"CRNN needs windows of at least 8x8 for three 2x2 poolings, "
                             f"got {window}x{channels}")
        layers: list[nn.Module] = []
        cin = 1
        for cout in (16, 32, 64):
            layers += [nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout),
                       nn.ReLU(), nn.MaxPool2d(2)]
            cin = cout
        self.features = nn.Sequential(*layers)
        self.steps = window // 8
        self.freq = channels // 8
        self.gru = nn.GRU(64 * self.freq, hidden, batch_first=True)
        self.feature_skip = feature_skip
        self.window_norm = window_norm
        extra = 2 * channels if feature_skip else 0
        self.embed = nn.Sequential(nn.Linear(hidden + extra, embedding), nn.ReLU())
        self.drop = nn.Dropout(dropout)
        self.head = nn.Linear(embedding, n_classes)
        self.n_classes = n_classes
        self.window = window
        self.channels = channels

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        emb = self.embedding(x)
        return torch.softmax(self.head(self.drop(emb)), dim=-1), emb

    def embedding(self, x: torch.Tensor) -> torch.Tensor:
        xin = x
        if self.window_norm:
            # Divide the window by its own mean absolute value (over time and electrodes):
            # removes a person's overall amplitude level before the convolutions; the
            # absolute level still reaches the dense layers through the feature skip.
            xin = x / (x.abs().mean(dim=(1, 2), keepdim=True) + 1e-2)
        f = self.features(xin.unsqueeze(1))               # (N, 64, W/8, C/8)
        seq = f.permute(0, 2, 1, 3).flatten(2)            # (N, W/8, 64*C/8): time steps
        _, h = self.gru(seq)                              # h: (1, N, hidden)
        z = h[0]
        if self.feature_skip:
            # Log mean absolute value and log waveform length per channel (two of Hudgins'
            # features, differentiable): whole-window energy that the small receptive field
            # of the convolutions only approximates. The log turns a gain into an offset.
            mav = x.abs().mean(dim=1)
            wl = (x[:, 1:] - x[:, :-1]).abs().mean(dim=1)
            z = torch.cat([z, torch.log(torch.cat([mav, wl], dim=1) + 1e-2)], dim=1)
        return self.embed(z)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.drop(self.embedding(x)))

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

A second addition, ``hudgins_skip``: all four of Hudgins' features (MAV, ZC, SSC, WL per
channel, as the baseline computes them, standardised with training statistics) join the GRU
state. The release model is a ``CRNNEnsemble`` of three such networks trained with different
seeds; both choices were made by leave-persons-out cross-validation (``export.cv``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from edge.preprocess import SIGN_DEADBAND


class CRNN(nn.Module):
    """Conv(16)-Pool-Conv(32)-Pool-Conv(64)-Pool, GRU(hidden), [+ log MAV, log WL],
    Dense(embedding), Dense(classes).

    ``forward`` returns ``(probabilities, embedding)``: the embedding (after the first dense
    layer) is what ``edge-calibrate`` fits a per-user head on.
    """

    # Buffers of the Hudgins skip (registered only when it is on).
    in_offset: torch.Tensor
    in_scale: torch.Tensor
    threshold: torch.Tensor
    feat_mean: torch.Tensor
    feat_std: torch.Tensor

    def __init__(self, n_classes: int, window: int = 52, channels: int = 8, hidden: int = 64,
                 embedding: int = 64, dropout: float = 0.3, feature_skip: bool = False,
                 window_norm: bool = False, hudgins_skip: bool = False) -> None:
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
        self.hudgins_skip = hudgins_skip
        extra = (2 * channels if feature_skip else 0) + (4 * channels if hudgins_skip else 0)
        if hudgins_skip:
            # Constants of fit_hudgins_constants (identity until then): the network input's
            # normalisation, to undo it, the amplitude threshold of ZC/SSC, and the
            # training mean/std of the features, to standardise them.
            self.register_buffer("in_offset", torch.zeros(channels))
            self.register_buffer("in_scale", torch.ones(channels))
            self.register_buffer("threshold", torch.ones(()))
            self.register_buffer("feat_mean", torch.zeros(4 * channels))
            self.register_buffer("feat_std", torch.ones(4 * channels))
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
        if self.hudgins_skip:
            z = torch.cat([z, (self.hudgins(x) - self.feat_mean) / self.feat_std], dim=1)
        return self.embed(z)

    def hudgins(self, x: torch.Tensor) -> torch.Tensor:
        """Hudgins' four features of the high-passed window, as ``edge.preprocess.
        feature_input`` computes them (MAV, ZC, SSC, WL per channel, counts per sample),
        from the normalised input ``x``. ``x * in_scale + in_offset`` is the same two
        float32 operations as ``edge.preprocess.feature_signal``, and the comparisons the
        same too, so the counts equal the numpy ones exactly. ZC and SSC are counts: no
        gradient flows through them, none is needed (they depend on the input only)."""
        xf = x * self.in_scale + self.in_offset
        d = xf[:, 1:] - xf[:, :-1]
        big = d.abs() >= self.threshold
        zc = (_sign_changes(xf) & big).float().sum(dim=1)
        ssc = (_sign_changes(d) & (big[:, :-1] | big[:, 1:])).float().sum(dim=1)
        w = float(x.shape[1])
        return torch.cat([xf.abs().mean(dim=1), zc / w, ssc / w, d.abs().sum(dim=1) / w],
                         dim=1)

    def fit_hudgins_constants(self, x: torch.Tensor, offset: Sequence[float],
                              scale: Sequence[float], threshold: float) -> None:
        """Set the Hudgins skip's constants: the input normalisation ``offset``/``scale``
        (to undo it), the ZC/SSC ``threshold``, and the mean/std of the features over the
        training windows ``x`` (to standardise them)."""
        with torch.no_grad():
            self.in_offset.copy_(torch.tensor(offset, dtype=torch.float32))
            self.in_scale.copy_(torch.tensor(scale, dtype=torch.float32))
            self.threshold.fill_(threshold)
            f = self.hudgins(x)
            self.feat_mean.copy_(f.mean(dim=0))
            self.feat_std.copy_(torch.clamp(f.std(dim=0), min=1e-6))

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.drop(self.embedding(x)))


def _sign_changes(v: torch.Tensor) -> torch.Tensor:
    """``edge.preprocess.sign_changes`` in torch (comparisons only; exports to ONNX)."""
    pos, neg = v > SIGN_DEADBAND, v < -SIGN_DEADBAND
    return (pos[:, :-1] & neg[:, 1:]) | (neg[:, :-1] & pos[:, 1:])


class CRNNEnsemble(nn.Module):
    """Several CRNNs trained with different seeds; the output is their mean probability.

    Members see the same input and differ only in initialisation and data order. Averaging
    them lowers the variance of cross-subject accuracy (several points from one seed or one
    epoch to the next), which is what held-out people suffer from most. The embedding is the
    members' embeddings side by side. ``edge-calibrate`` adapts every member on its own.
    """

    def __init__(self, members: list[CRNN]) -> None:
        super().__init__()
        if not members:
            raise ValueError("an ensemble needs at least one member")
        shapes = {(m.n_classes, m.window, m.channels) for m in members}
        if len(shapes) != 1:
            raise ValueError(f"ensemble members differ in (classes, window, channels): "
                             f"{sorted(shapes)}")
        self.members = nn.ModuleList(members)

    def _first(self) -> CRNN:
        first = self.members[0]
        assert isinstance(first, CRNN)
        return first

    @property
    def n_classes(self) -> int:
        return self._first().n_classes

    @property
    def window(self) -> int:
        return self._first().window

    @property
    def channels(self) -> int:
        return self._first().channels

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        outs = [m(x) for m in self.members]
        probs = torch.stack([p for p, _ in outs]).mean(dim=0)
        return probs, torch.cat([e for _, e in outs], dim=1)


def members_of(model: CRNN | CRNNEnsemble) -> list[CRNN]:
    """The CRNNs of ``model``: itself, or an ensemble's members."""
    return list(model.members) if isinstance(model, CRNNEnsemble) else [model]  # type: ignore[arg-type]

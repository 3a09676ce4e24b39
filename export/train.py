"""CPU training of the CRNN and the Hudgins/LDA baseline.

Training is reproducible: every random source is seeded, torch runs deterministic
algorithms on a fixed number of threads (2: the budget of the target and of this machine),
and early stopping counts epochs, never wall-clock time.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import torch
from sklearn.discriminant_analysis import LinearDiscriminantAnalysis
from sklearn.pipeline import Pipeline
from sklearn.preprocessing import StandardScaler
from torch import nn

from edge.orientation import orientation_permutations
from edge.preprocess import PreprocessConfig
from export.model import CRNN, CRNNEnsemble

Log = Callable[[str], None]


@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of the CRNN; chosen on validation people only, never on test people."""

    #: Length of the cosine schedule (the rate reaches zero at its end); early stopping on the
    #: validation people may shorten it, and the refit then anneals over the chosen length.
    #: 6, not 30: by leave-persons-out cross-validation (``python -m export.cv``) six epochs
    #: annealed to zero reached 82.2 %, the non-annealed schedule 80.7 % (mean of epochs
    #: 2-3), ten epochs 82.2 % in twice the time.
    epochs: int = 6
    patience: int = 5
    batch_size: int = 256
    lr: float = 2e-3
    weight_decay: float = 1e-4
    #: GRU width. 32 rather than 64: best of the runs on the validation people (87 % vs
    #: 80-84 %, with run-to-run noise of several points on three people) and it halves the
    #: GRU, whose weights onnxruntime cannot quantise.
    hidden: int = 32
    embedding: int = 64
    dropout: float = 0.3
    feature_skip: bool = True
    #: Random per-window gain in [1/g, g]: people differ in skin, fat and contact, so the same
    #: gesture arrives at different amplitudes; this teaches the network not to rely on level.
    gain_augment: float = 1.5
    #: Random circular shift of the electrodes by up to this many positions: the armband sits
    #: at a slightly different angle on every forearm. Off: in an early trial a one-electrode
    #: shift (45 deg) lowered held-out accuracy (that trial was scored on the test people;
    #: the export report discloses it). Re-evaluated properly, with a per-window shift, by
    #: leave-persons-out cross-validation on the non-test persons (``python -m export.cv``):
    #: 75.5 % against 80.2 % without, so it stays off.
    rotate_augment: int = 0
    #: Each window worn in one of the 16 whole-electrode orientations at random (8 rotations x
    #: 2 directions; ``edge.orientation``), so the network itself does not care how the band
    #: is worn. Off: leave-persons-out cross-validation with the held-out people worn in
    #: random orientations (``python -m export.orient_aug_cv``, docs/orientation.md) found the
    #: channel-pattern detector in front of the plain network better.
    orientation_augment: bool = False
    #: Random per-window, per-electrode gain in [1/g, g] on top of ``gain_augment``:
    #: skin contact differs electrode by electrode (1 disables). Chosen by leave-persons-out
    #: cross-validation on the non-test persons (``python -m export.cv``): 80.7 / 80.8 %
    #: against 80.2 / 77.8 % without, training seeds 0 / 1.
    channel_gain_augment: float = 1.3
    #: Divide each window by its own mean absolute value inside the network (see
    #: ``export.model.CRNN``). Off: 77.2 % in cross-validation against 80.2 % without
    #: (72.4 % together with rotation).
    window_norm: bool = False
    #: Standard deviation of additive noise, in normalised units.
    noise_augment: float = 0.0
    #: Exponential moving average of the weights (0 disables). Meant to steady the epoch-to-
    #: epoch swings of cross-subject accuracy; off, since validation peaks within two epochs,
    #: before an average has formed.
    ema: float = 0.0
    label_smoothing: float = 0.0
    #: Hudgins' four features (MAV, ZC, SSC, WL per channel, standardised) concatenated to
    #: the GRU state, computed in the graph (``export.model.CRNN.hudgins``): the counts the
    #: baseline uses, which the convolutions only approximate. Cross-validation
    #: (``python -m export.cv``): 83.0 % against 82.2 % without (6 annealed epochs).
    hudgins_skip: bool = True
    #: Networks trained with seeds seed, seed+1, ... and averaged (``CRNNEnsemble``).
    #: Cross-validation: 3 members 83.2 % against 82.2 % for one; with the Hudgins skip
    #: 83.9 %. Costs three times the training and inference time (about 0.6 ms per window
    #: on this machine, against a 25 ms stride).
    members: int = 3
    seed: int = 0
    threads: int = 2

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def set_determinism(seed: int, threads: int) -> None:
    """Seed every generator and fix torch's threads so a run repeats bit for bit."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)


def predict_torch(model: CRNN | CRNNEnsemble, x: np.ndarray, batch: int = 2048
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Probabilities and embeddings of ``x`` (already network input) in eval mode."""
    model.eval()
    probs, embs = [], []
    with torch.inference_mode():
        for i in range(0, len(x), batch):
            p, e = model(torch.from_numpy(x[i:i + batch]))
            probs.append(p.numpy())
            embs.append(e.numpy())
    return np.concatenate(probs), np.concatenate(embs)


def _ema_update(ema_model: nn.Module, model: nn.Module, decay: float) -> None:
    with torch.no_grad():
        for e, p in zip(ema_model.parameters(), model.parameters(), strict=True):
            e.mul_(decay).add_(p.detach(), alpha=1.0 - decay)
        # BatchNorm running statistics are already averages: copy them.
        for e, b in zip(ema_model.buffers(), model.buffers(), strict=True):
            e.copy_(b)


def train_crnn(x_train: np.ndarray, y_train: np.ndarray, x_val: np.ndarray, y_val: np.ndarray,
               n_classes: int, cfg: TrainConfig, log: Log = print,
               fixed_epochs: int | None = None,
               on_epoch: Callable[[int, CRNN], None] | None = None,
               pre: PreprocessConfig | None = None,
               ) -> tuple[CRNN, dict[str, object]]:
    """Train on ``(x_train, y_train)`` with early stopping on validation accuracy.

    With ``fixed_epochs`` it runs exactly that many epochs of the same schedule and keeps
    the last weights (the refit on training + validation people once early stopping has
    chosen the epoch count); ``x_val`` may then be empty. ``on_epoch(epoch, model)`` is called
    after every epoch (``export.cv`` scores its held-out fold there). ``pre`` is the fitted
    preprocessing that made the inputs; ``hudgins_skip`` needs it.

    Inputs are ``edge.preprocess.network_input`` arrays ``(k, W, C)`` float32. Returns the
    model with the weights of the best validation epoch, and a history for the manifest.
    Prints one line per epoch (loss, validation accuracy, seconds).
    """
    set_determinism(cfg.seed, cfg.threads)
    model = CRNN(n_classes, window=x_train.shape[1], channels=x_train.shape[2],
                 hidden=cfg.hidden, embedding=cfg.embedding, dropout=cfg.dropout,
                 feature_skip=cfg.feature_skip, window_norm=cfg.window_norm,
                 hudgins_skip=cfg.hudgins_skip)
    if cfg.hudgins_skip:
        if pre is None or not pre.fitted:
            raise ValueError("hudgins_skip needs the fitted preprocessing of the inputs (pre=...)")
        model.fit_hudgins_constants(torch.from_numpy(x_train[::7]), pre.offset, pre.scale,
                                    pre.feature_threshold)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs)
    loss_fn = nn.CrossEntropyLoss(label_smoothing=cfg.label_smoothing)
    ema_model = copy.deepcopy(model) if cfg.ema > 0 else None
    rng = np.random.default_rng(cfg.seed)
    xt = torch.from_numpy(x_train)
    yt = torch.from_numpy(y_train)
    best_acc, best_state, best_epoch, stale = -1.0, copy.deepcopy(model.state_dict()), 0, 0
    epochs_log: list[dict[str, float]] = []
    t0 = time.monotonic()
    last = cfg.epochs if fixed_epochs is None else fixed_epochs
    # orientation_augment: each window's channels in one of the 16 orders a wearer may give.
    perms = orientation_permutations(xt.shape[2]) if cfg.orientation_augment else None
    for epoch in range(1, last + 1):
        te = time.monotonic()
        model.train()
        order = torch.from_numpy(rng.permutation(len(xt)))
        total, seen = 0.0, 0
        for i in range(0, len(order), cfg.batch_size):
            idx = order[i:i + cfg.batch_size]
            xb, yb = xt[idx], yt[idx]
            if cfg.gain_augment > 1.0:
                g = np.exp(rng.uniform(-np.log(cfg.gain_augment), np.log(cfg.gain_augment),
                                       size=(len(idx), 1, 1))).astype(np.float32)
                xb = xb * torch.from_numpy(g)
            if cfg.channel_gain_augment > 1.0:
                lg = np.log(cfg.channel_gain_augment)
                g = np.exp(rng.uniform(-lg, lg, size=(len(idx), 1, xb.shape[2])))
                xb = xb * torch.from_numpy(g.astype(np.float32))
            if cfg.rotate_augment > 0:
                # One shift per window: out[..., c] = in[..., c - shift] (circular).
                shift = rng.integers(-cfg.rotate_augment, cfg.rotate_augment + 1,
                                     size=len(idx))
                ch = xb.shape[2]
                cols = (np.arange(ch)[None, :] - shift[:, None]) % ch
                xb = torch.gather(xb, 2, torch.from_numpy(cols)[:, None, :]
                                  .expand(-1, xb.shape[1], -1))
            if perms is not None:
                cols = perms[rng.integers(0, len(perms), size=len(idx))]
                xb = torch.gather(xb, 2, torch.from_numpy(cols)[:, None, :]
                                  .expand(-1, xb.shape[1], -1))
            if cfg.noise_augment > 0:
                xb = xb + cfg.noise_augment * torch.from_numpy(
                    rng.standard_normal(xb.shape).astype(np.float32))
            opt.zero_grad()
            loss = loss_fn(model.logits(xb), yb)
            loss.backward()
            opt.step()
            if ema_model is not None:
                _ema_update(ema_model, model, cfg.ema)
            total += float(loss.detach()) * len(idx)
            seen += len(idx)
        sched.step()
        scored = ema_model if ema_model is not None else model
        if on_epoch is not None:
            on_epoch(epoch, scored)
        if fixed_epochs is not None:
            secs = time.monotonic() - te
            epochs_log.append({"epoch": epoch, "loss": total / seen, "seconds": secs})
            log(f"  refit epoch {epoch:2d}/{last}  loss {total / seen:.4f}  {secs:5.1f} s")
            best_state, best_epoch = copy.deepcopy(scored.state_dict()), epoch
            continue
        probs, _ = predict_torch(scored, x_val)
        acc = float((probs.argmax(1) == y_val).mean())
        secs = time.monotonic() - te
        epochs_log.append({"epoch": epoch, "loss": total / seen, "val_accuracy": acc,
                           "seconds": secs})
        log(f"  epoch {epoch:2d}/{cfg.epochs}  loss {total / seen:.4f}  "
            f"val acc {acc * 100:5.1f} %  {secs:5.1f} s")
        if acc > best_acc:
            best_acc, best_state, best_epoch, stale = acc, copy.deepcopy(scored.state_dict()), \
                epoch, 0
        else:
            stale += 1
            if stale >= cfg.patience:
                log(f"  early stop: no validation gain for {cfg.patience} epochs "
                    f"(best epoch {best_epoch})")
                break
    model.load_state_dict(best_state)
    model.eval()
    history = {"epochs_run": len(epochs_log), "best_epoch": best_epoch,
               "best_val_accuracy": best_acc, "seconds": time.monotonic() - t0,
               "epochs": epochs_log}
    return model, history


def train_baseline(f_train: np.ndarray, y_train: np.ndarray) -> Pipeline:
    """Standardise Hudgins features, then LDA (the classic myoelectric baseline)."""
    pipe = Pipeline([("scale", StandardScaler()),
                     ("lda", LinearDiscriminantAnalysis(solver="lsqr", shrinkage="auto"))])
    pipe.fit(f_train.astype(np.float64), y_train)
    return pipe

"""edge.preprocess: windows, the per-window high-pass, normalisation, Hudgins features."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from edge.errors import ConfigError
from edge.preprocess import (
    PreprocessConfig,
    feature_input,
    fit_normalisation,
    highpass,
    highpass_coefficients,
    hudgins_features,
    network_input,
    sliding_windows,
)

REPO = Path(__file__).resolve().parents[1]


def reference_highpass(x: np.ndarray, fc: float, fs: float) -> np.ndarray:
    """The difference equation, sample by sample, in float64, from steady state."""
    b0, a1 = highpass_coefficients(fc, fs)
    y = np.zeros_like(x, dtype=np.float64)
    for t in range(1, x.shape[1]):
        y[:, t] = b0 * (x[:, t] - x[:, t - 1]) - a1 * y[:, t - 1]
    return y


def raw_windows(k: int = 64, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(-128, 128, (k, 52, 8)).astype(np.int16)


def test_sliding_windows_positions() -> None:
    sig = np.arange(30 * 2).reshape(30, 2)
    w = sliding_windows(sig, 10, 5)
    assert w.shape == (5, 10, 2)
    np.testing.assert_array_equal(w[2], sig[10:20])
    assert sliding_windows(sig[:9], 10, 5).shape == (0, 10, 2)


def test_highpass_is_the_causal_first_order_filter() -> None:
    x = raw_windows().astype(np.float32)
    np.testing.assert_allclose(highpass(x, 2.0, 200.0), reference_highpass(x, 2.0, 200.0),
                               atol=1e-3)


def test_highpass_removes_offset_and_is_causal() -> None:
    x = raw_windows(4).astype(np.float32)
    y = highpass(x, 2.0, 200.0)
    np.testing.assert_allclose(highpass(x + 100.0, 2.0, 200.0), y, atol=1e-3)
    changed = x.copy()
    changed[:, 30:] += 50.0
    # Samples before the change are untouched: the filter does not look ahead.
    np.testing.assert_array_equal(highpass(changed, 2.0, 200.0)[:, :30], y[:, :30])


def test_single_window_equals_its_row_in_a_batch() -> None:
    x = raw_windows(200)
    cfg = fit_normalisation(x, PreprocessConfig.for_mode("raw"))
    batch_net, batch_feat = network_input(x, cfg), feature_input(x, cfg)
    for i in (0, 7, 199):
        np.testing.assert_array_equal(network_input(x[i], cfg)[0], batch_net[i])
        np.testing.assert_array_equal(feature_input(x[i], cfg)[0], batch_feat[i])


@pytest.mark.parametrize("kind", ["standard", "minmax"])
def test_normalisation_constants(kind: str) -> None:
    x = raw_windows(300)
    cfg = fit_normalisation(x, PreprocessConfig.for_mode("raw", normalisation=kind))
    z = network_input(x, cfg).reshape(-1, 8)
    if kind == "standard":
        np.testing.assert_allclose(z.mean(0), 0, atol=1e-3)
        np.testing.assert_allclose(z.std(0), 1, atol=1e-3)
    else:
        np.testing.assert_allclose(z.min(0), 0, atol=1e-5)
        np.testing.assert_allclose(z.max(0), 1, atol=1e-5)
    assert PreprocessConfig.from_dict(cfg.to_dict()) == cfg


def test_hudgins_features_on_a_known_signal() -> None:
    w = np.zeros((1, 8, 1), dtype=np.float32)
    w[0, :, 0] = [0, 4, -4, 4, -4, 4, 4, 4]
    f = hudgins_features(w, threshold=1.0)
    mav, zc, ssc, wl = f[0]
    assert mav == pytest.approx(28 / 8)
    assert zc == pytest.approx(4 / 8)    # 4 -> -4 -> 4 -> -4 -> 4
    assert ssc == pytest.approx(4 / 8)   # peaks/troughs at samples 1..4
    assert wl == pytest.approx((4 + 8 * 4 + 0 + 0) / 8)


def test_smoothed_mode_defaults() -> None:
    cfg = PreprocessConfig.for_mode("smoothed")
    assert (cfg.window, cfg.sample_rate_hz, cfg.highpass_hz) == (50, 50.0, None)
    x = np.random.default_rng(0).integers(0, 2000, (10, 50, 8)).astype(np.uint16)
    cfg = fit_normalisation(x, cfg)
    assert network_input(x, cfg).shape == (10, 50, 8)


@pytest.mark.parametrize("bad", [
    {"window": 2}, {"highpass_hz": 150.0}, {"normalisation": "zscore"},
    {"offset": (0.0,) * 3, "scale": (1.0,) * 3}, {"mode": "filtered"},
])
def test_config_errors_name_the_field(bad: dict[str, object]) -> None:
    with pytest.raises(ConfigError):
        PreprocessConfig(**bad)  # type: ignore[arg-type]


def test_unfitted_config_is_refused() -> None:
    with pytest.raises(ConfigError, match="constants"):
        network_input(raw_windows(1), PreprocessConfig.for_mode("raw"))


def test_wrong_window_shape_is_refused() -> None:
    cfg = fit_normalisation(raw_windows(4), PreprocessConfig.for_mode("raw"))
    with pytest.raises(ValueError, match="52 samples x 8 channels"):
        network_input(np.zeros((50, 8)), cfg)


def test_edge_modules_import_without_torch() -> None:
    code = ("import sys; sys.modules['torch'] = None; sys.modules['sklearn'] = None\n"
            "import edge.preprocess, edge.manifest, edge.inference\n"
            "assert 'export' not in sys.modules\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr

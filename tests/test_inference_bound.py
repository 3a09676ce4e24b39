"""``Classifier.predict`` with its input and output bound to arrays made once: the same
numbers as ``session.run`` for every shipped EMG variant, and a fresh array each call."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edge.inference import Classifier

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("variant", ["fp32", "int8", "baseline"])
def test_bound_predict_equals_session_run(variant: str) -> None:
    clf = Classifier.from_manifest(REPO / "models" / "emg-raw", variant, force=True)
    assert clf._bound is not None, f"{variant}: the one-window path is not bound"
    rng = np.random.default_rng(7)
    outputs = []
    for _ in range(5):
        window = rng.integers(-128, 128, (clf.window, clf.channels)).astype(np.int16)
        got = clf.predict(window)
        # The same graph through session.run (the same kernels; a tolerance in case a kernel
        # takes another path for another buffer's alignment on some CPU).
        want = clf.run_prepared(clf.prepare(window))[0]
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
        outputs.append(got)
    # Each call returns its own array: a later window must not overwrite an earlier result.
    assert not np.array_equal(outputs[0], outputs[1])
    assert all(not np.shares_memory(a, b) for a, b in zip(outputs, outputs[1:], strict=False))

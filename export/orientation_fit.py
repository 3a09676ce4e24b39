"""The channel-pattern orientation template: fitted on a model's training people, and the
leave-one-person-out cross-validation that chose its settings.

``fit_template`` is what ``edge-export`` stores in the manifest (``orientation``);
``python -m export.orientation_sweep --fit-template`` adds it to an existing model folder
(fitted on the manifest's ``fitted_on`` people, recomputed from the data: the same numbers
an export writes). ``cross_validate`` holds each non-test person out in turn, fits the
template on the others and streams the held-out person's windows in recorded order (at the
runtime's stride) through the detector's scores: how often the orientation is found after
the first N active windows. Detection is equivariant (every score of a person worn in
orientation ``o`` is the score of the person as recorded under another orientation, and
ties are broken only by order), so finding the recorded orientation of a person is finding
any of the 16; the sweep checks that on the test persons too.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from edge.orientation import ChannelTemplate
from edge.preprocess import PreprocessConfig
from export.data import Dataset, windows_of

#: Windows of the training people the template is fitted on: every 10th sample (as training).
FIT_STRIDE = 10


def fit_template(ds: Dataset, persons: Sequence[str], pre: PreprocessConfig,
                 stride: int = FIT_STRIDE, softness: float | None = None) -> ChannelTemplate:
    """The template of ``persons`` of ``ds`` (their labelled windows at ``stride``)."""
    x, y, _ = windows_of(ds.select(persons), pre, stride=stride)
    t = ChannelTemplate.fit(x, y, pre.mode, fitted_on=sorted(persons))
    if softness is None:
        return t
    return ChannelTemplate(t.patterns, t.activity, t.mode, t.offset, softness, t.fitted_on)


def cross_validate(ds: Dataset, persons: Sequence[str], pre: PreprocessConfig,
                   softness: Sequence[float], budgets: Sequence[int],
                   stride: int | None = None) -> dict[str, Any]:
    """Leave-one-person-out over ``persons``: ``{softness: {budget: found}}`` (``budget`` 0:
    the whole session) and who was missed."""
    step = pre.stride if stride is None else stride
    out: dict[str, Any] = {"persons": list(persons), "stride": step, "found": {},
                           "missed": {}}
    held = {p: windows_of(ds.select([p]), pre, stride=step)[0] for p in persons}
    for soft in softness:
        found = {b: 0 for b in budgets}
        missed: dict[int, list[str]] = {b: [] for b in budgets}
        for p in persons:
            t = fit_template(ds, [q for q in persons if q != p], pre, softness=soft)
            x = held[p]
            s = t.window_scores(x[t.active(x)])
            for b in budgets:
                part = s if b == 0 else s[:b]
                ok = int(np.argmin(part.sum(axis=0))) == 0
                found[b] += ok
                if not ok:
                    missed[b].append(p)
        out["found"][str(soft)] = {str(b): found[b] for b in budgets}
        out["missed"][str(soft)] = {str(b): missed[b] for b in budgets}
    return out

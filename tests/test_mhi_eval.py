"""edge-eval --pipeline mhi: per-clip scoring rules and the JSON shape, on real renders and
real onnxruntime sessions of constant-probability models."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from export.mhi_eval import evaluate_mhi, main
from export.render_gestures import write_dataset
from tests.mhi_fakes import model_folder


@pytest.fixture(scope="module")
def renders(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("renders")
    write_dataset(out, seed=11, clips=22)
    return out


def test_a_silent_model_scores_exactly_the_none_clips(renders: Path, tmp_path: Path):
    result = evaluate_mhi(model_folder(tmp_path, {"none": 0.99}), renders, ["fp32"],
                          log=lambda s: None)
    clips = result["clips"]
    assert len(clips) == result["fp32"]["clips"] == 22
    assert all(c["fired"]["fp32"] == [] for c in clips)
    assert [c["scored"]["fp32"] for c in clips] == [c["label"] == "none" for c in clips]
    assert result["fp32"]["scored"] == pytest.approx(2 / 22)
    assert result["fp32"]["wrong_command_clips"] == 0  # silence moves nothing
    # the EMG evaluation's keys, per arm here
    assert {"per_person", "mean", "min", "windows", "confusion", "fit"} <= set(result["fp32"])
    assert set(result["fp32"]["per_person"]) <= {"left", "right"}


def test_a_model_that_always_says_up_scores_only_up_clips_that_fire_once(renders: Path,
                                                                           tmp_path: Path):
    result = evaluate_mhi(model_folder(tmp_path, {"up": 0.95}), renders, ["fp32"],
                          log=lambda s: None)
    for c in result["clips"]:
        fired = c["fired"]["fp32"]
        assert set(fired) <= {"up"}
        assert c["scored"]["fp32"] == (fired == ["up"] if c["label"] == "up" else
                                       c["label"] == "none" and fired == [])
    # at least the up clips fire (they move), so some clip is scored and some is not
    assert any(c["scored"]["fp32"] for c in result["clips"] if c["label"] == "up")
    # every clip of another gesture (or none) that fired "up" moved the arm wrongly
    wrong = [c for c in result["clips"] if c["label"] != "up" and c["fired"]["fp32"]]
    assert wrong and result["fp32"]["wrong_command_clips"] == len(wrong)


def test_the_command_prints_json_with_per_clip_outcomes(renders: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]):
    folder = model_folder(tmp_path, {"none": 0.99})
    assert main(["--model", str(folder), "--dataset", str(renders), "--variants", "fp32",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["pipeline"] == "mhi" and len(out["clips"]) == 22
    assert main(["--model", str(tmp_path / "missing"), "--dataset", str(renders)]) == 2


def test_edge_eval_dispatches_the_mhi_pipeline(renders: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]):
    from export.evaluate import main as edge_eval

    folder = model_folder(tmp_path, {"none": 0.99})
    assert edge_eval(["--pipeline", "mhi", "--model", str(folder), "--dataset", str(renders),
                      "--variants", "fp32", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["fp32"]["clips"] == 22


def test_lost_frames_are_seeded_by_clip_and_frame_and_recorded(renders: Path, tmp_path: Path):
    from export.mhi_eval import lost_frames

    assert lost_frames("a", 50, 0.2) == lost_frames("a", 50, 0.2) != lost_frames("b", 50, 0.2)
    assert lost_frames("a", 50, 0.0) == []
    assert 450 <= len(lost_frames("a", 10_000, 0.05)) <= 550
    result = evaluate_mhi(model_folder(tmp_path, {"up": 0.95}), renders, ["fp32"],
                          log=lambda s: None, drop=0.1)
    assert result["lost_frames"] == {"fraction": 0.1, "numbered": True}
    # a model that always says "up" still fires once on a moving up clip with frames lost
    assert any(c["fired"]["fp32"] == ["up"] for c in result["clips"] if c["label"] == "up")

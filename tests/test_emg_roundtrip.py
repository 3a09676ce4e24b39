"""A quick train -> export -> evaluate -> calibrate round trip on four real people.

One ``edge-export --quick`` run (module fixture) feeds every test here: the exported files
and manifest, the runtime Classifier against the training code path, the int8 gate with a
deliberately damaged int8 model, ``edge-eval`` on a root with other session names, and
``edge-calibrate`` on one person's folder with its own gesture names.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from edge.errors import ModelError
from edge.inference import Classifier, sha256_file
from edge.manifest import load_manifest
from edge.orientation import template_of
from edge.preprocess import PreprocessConfig, network_input
from export import calibrate as calibrate_cli
from export import evaluate as evaluate_cli
from export.cli import main as export_main
from export.data import load_dataset, windows_of
from export.evaluate import evaluate_cross_subject
from export.model import CRNN, CRNNEnsemble
from export.onnx_export import onnx_input_shape
from export.package import CHECKPOINT, ModelFolder, load_checkpoint
from export.train import TrainConfig, train_crnn

PEOPLE = ["Female0", "Female1", "Male0", "Male1"]


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory, shared_data: Path) -> Path:
    out = tmp_path_factory.mktemp("emg") / "models"
    rc = export_main(["--data", str(shared_data), "--out", str(out), "--quick",
                      "--persons", ",".join(PEOPLE), "--no-per-user"])
    assert rc == 0
    return out


def test_export_writes_files_and_manifest(exported: Path) -> None:
    m = load_manifest(exported)
    for v in ("fp32", "int8", "baseline"):
        e = m.entry(v)
        assert sha256_file(exported / e.file) == e.sha256
        assert (exported / e.file).stat().st_size == e.size_bytes
        assert "cross_subject" in e.accuracy
    assert (exported / "report.md").is_file()
    assert list(exported.glob("confusion_cross-subject_*.png"))
    tr = m.raw["training"]
    assert set(tr["persons"]["train"] + tr["persons"]["validation"]
               + tr["persons"]["test"]) == set(PEOPLE)
    assert not set(tr["persons"]["train"]) & set(tr["persons"]["test"])
    assert m.entry("int8").size_bytes < m.entry("fp32").size_bytes
    assert "onnxruntime" in m.raw["versions"]
    # The orientation template (model.orientation = "auto") comes from the training people.
    template = template_of(m.raw)
    assert template is not None and template.channels == 8
    assert set(template.fitted_on) and not set(template.fitted_on) & set(tr["persons"]["test"])
    # The batch dimension is symbolic in the ONNX files themselves.
    for v in ("fp32", "int8"):
        shape = onnx_input_shape(exported / m.entry(v).file)
        assert isinstance(shape[0], str) and shape[1:] == [52, 8]
    gru = [n.op_type for n in onnx.load(str(exported / m.entry("int8").file)).graph.node]
    assert "GRU" in gru and "QuantizeLinear" in gru


def test_runtime_path_equals_training_path(exported: Path, myo_root: Path) -> None:
    m = load_manifest(exported)
    ds = load_dataset(myo_root, persons=["Male0"])
    x, _, _ = windows_of(ds.recordings[:3], m.preprocessing)
    trained = network_input(x, m.preprocessing)          # what training and edge-eval use
    clf = Classifier.from_manifest(exported, "fp32")
    for i in (0, len(x) // 2, len(x) - 1):
        np.testing.assert_array_equal(clf.prepare(x[i]), trained[i:i + 1])
        np.testing.assert_allclose(clf.predict(x[i]), clf.run_prepared(trained[i:i + 1])[0],
                                   rtol=0, atol=1e-6)
    probs = clf.predict_batch(x)
    assert probs.shape == (len(x), 7)
    np.testing.assert_allclose(probs.sum(1), 1.0, atol=1e-5)
    base = Classifier.from_manifest(exported, "baseline")
    assert base.predict(x[0]).shape == (7,)


def test_ensemble_graph_is_the_mean_of_its_members(exported: Path, myo_root: Path) -> None:
    """The quick export ships a two-member ensemble, as the release export does (three):
    one ONNX graph whose output is the members' mean probability, int8 convolutions and
    dense layers, and the Hudgins features computed in fp32."""
    m = load_manifest(exported)
    model = load_checkpoint(exported / CHECKPOINT)
    assert isinstance(model, CRNNEnsemble) and len(model.members) == 2
    assert all(member.hudgins_skip for member in model.members)
    ds = load_dataset(myo_root, persons=["Male0"])
    x = network_input(windows_of(ds.recordings[:2], m.preprocessing)[0], m.preprocessing)
    with torch.inference_mode():
        members = [member(torch.from_numpy(x))[0].numpy() for member in model.members]
    clf = Classifier.from_manifest(exported, "fp32")
    np.testing.assert_allclose(clf.run_prepared(x), np.mean(members, axis=0), atol=1e-5)
    # The members are not copies of each other (different seeds).
    assert (members[0].argmax(1) != members[1].argmax(1)).any() or \
        not np.allclose(members[0], members[1], atol=1e-3)
    int8 = onnx.load(str(exported / m.entry("int8").file)).graph
    assert [n.op_type for n in int8.node].count("GRU") == 2
    produced_by = {o: n.op_type for n in int8.node for o in n.output}
    quantised = {n.op_type for n in int8.node
                 if any(produced_by.get(i) == "DequantizeLinear" for i in n.input)}
    assert {"Conv", "Gemm"} <= quantised
    assert not quantised & {"Less", "Sub", "Mul", "Abs"}, quantised


def test_int8_gate_marks_a_damaged_model_unfit(exported: Path, tmp_path: Path,
                                               myo_root: Path) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(exported, bad)
    m = load_manifest(bad)
    int8_path = bad / m.entry("int8").file
    model = onnx.load(str(int8_path))
    # Damage the int8 model: flip the sign of every per-channel weight scale of the convs.
    for init in model.graph.initializer:
        if init.name.endswith("_scale") and init.dims and init.dims[0] in (16, 32, 64):
            arr = onnx.numpy_helper.to_array(init) * -1.0
            init.CopyFrom(onnx.numpy_helper.from_array(arr.astype(np.float32), init.name))
    onnx.save(model, str(int8_path))
    raw = json.loads((bad / "manifest.json").read_text())
    raw["models"]["int8"]["sha256"] = sha256_file(int8_path)
    raw["models"]["int8"]["size_bytes"] = int8_path.stat().st_size
    folder = ModelFolder(bad, raw)
    folder.finish()
    test_people = raw["training"]["persons"]["test"]
    ds = load_dataset(myo_root, persons=test_people)
    res = evaluate_cross_subject(bad, ds, test_people)
    fit = folder.apply_int8_gate(res["fp32"]["mean"], res["int8"]["mean"],
                                 res["int8"]["agreement_with_fp32"], "test")
    folder.finish()
    assert not fit and raw["models"]["int8"]["gate"]["loss_points"] > 1.0
    with pytest.raises(ModelError, match="unfit"):
        Classifier.from_manifest(bad, "int8")
    assert Classifier.from_manifest(bad, "int8", force=True).predict(
        np.zeros((52, 8), np.int16)).shape == (7,)
    # The shipped int8 of the same export passed the gate.
    assert load_manifest(exported).entry("int8").fit


def _eval_root(tmp_path: Path, myo_root: Path) -> Path:
    """A root it has never seen: a new person name with sessions Test0 / Test1."""
    root = tmp_path / "evalset"
    (root / "Newcomer").mkdir(parents=True)
    (root / "Newcomer" / "Test0").symlink_to(myo_root / "Male0" / "training0")
    (root / "Newcomer" / "Test1").symlink_to(myo_root / "Female0" / "training0")
    return root


def test_edge_eval_cross_subject_json(exported: Path, tmp_path: Path, myo_root: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    root = _eval_root(tmp_path, myo_root)
    assert evaluate_cli.main(["--model", str(exported), "--dataset", str(root),
                              "--protocol", "cross-subject", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for v in ("fp32", "int8", "baseline"):
        assert set(out[v]["per_person"]) == {"Newcomer"}
        assert 0.0 <= out[v]["mean"] <= 1.0 and out[v]["min"] == out[v]["mean"]
        assert np.asarray(out[v]["confusion"]).shape == (7, 7)


def test_edge_eval_per_user_tables(exported: Path, tmp_path: Path, myo_root: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    root = _eval_root(tmp_path, myo_root)
    assert evaluate_cli.main(["--model", str(exported), "--dataset", str(root),
                              "--protocol", "per-user", "--calibration-session",
                              "Test0"]) == 0
    text = capsys.readouterr().out
    assert "Newcomer" in text and "mean" in text and "confusion matrix, int8" in text


def test_edge_eval_leaves_out_training_people(exported: Path, myo_root: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    assert evaluate_cli.main(["--model", str(exported), "--dataset", str(myo_root),
                              "--persons", ",".join(PEOPLE), "--protocol", "cross-subject",
                              "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    test_people = load_manifest(exported).raw["training"]["persons"]["test"]
    assert sorted(out["fp32"]["per_person"]) == sorted(test_people)


def test_edge_calibrate_new_gesture_names(exported: Path, tmp_path: Path,
                                          myo_root: Path) -> None:
    rec = tmp_path / "rec" / "me"
    rec.mkdir(parents=True)
    (rec / "session1").symlink_to(myo_root / "Male1" / "training0")
    names = ["rest", "radial", "flex", "ulnar", "extend", "close", "open"]
    (rec / "classes.json").write_text(json.dumps({"classes": names}))
    out = tmp_path / "mine"
    assert calibrate_cli.main(["--model", str(exported), "--recordings", str(rec),
                               "--out", str(out)]) == 0
    m = load_manifest(out)
    assert m.classes == tuple(names)
    assert m.raw["training"]["persons"]["train"] == ["me"]
    for v in ("fp32", "baseline"):
        assert m.entry(v).accuracy["calibration_data"] > 0.9
    clf = Classifier.from_manifest(out, "int8", force=True)
    assert clf.predict(np.zeros((52, 8), np.int16)).shape == (7,)


@pytest.mark.parametrize("method", ["head", "all"])
def test_edge_calibrate_gradient_methods_adapt_every_member(
        exported: Path, tmp_path: Path, myo_root: Path, method: str) -> None:
    """``head`` (dense layers, graph patched) and ``all`` (every layer, graph re-exported)
    on the shipped ensemble: every member changes, the graph still computes their mean."""
    rec = tmp_path / "rec" / "me"
    rec.mkdir(parents=True)
    (rec / "session1").symlink_to(myo_root / "Male1" / "training0")
    out = tmp_path / method
    assert calibrate_cli.main(["--model", str(exported), "--recordings", str(rec),
                               "--out", str(out), "--method", method, "--epochs", "2"]) == 0
    before, after = load_checkpoint(exported / CHECKPOINT), load_checkpoint(out / CHECKPOINT)
    assert isinstance(after, CRNNEnsemble) and len(after.members) == 2
    changed = "features.0.weight" if method == "all" else "head.weight"
    for i in range(2):
        assert not torch.equal(before.state_dict()[f"members.{i}.{changed}"],
                               after.state_dict()[f"members.{i}.{changed}"])
        if method == "head":  # the trunk stays as shipped
            assert torch.equal(before.state_dict()[f"members.{i}.features.0.weight"],
                               after.state_dict()[f"members.{i}.features.0.weight"])
    m = load_manifest(out)
    assert m.entry("fp32").accuracy["calibration_data"] > 0.9


def test_training_is_reproducible() -> None:
    rng = np.random.default_rng(0)
    x = rng.standard_normal((96, 52, 8)).astype(np.float32)
    y = rng.integers(0, 3, 96)
    cfg = TrainConfig(epochs=1, batch_size=32)
    pre = PreprocessConfig.for_mode("raw").with_constants([0.0] * 8, [1.0] * 8)
    a, _ = train_crnn(x, y, x[:16], y[:16], 3, cfg, log=lambda s: None, pre=pre)
    b, _ = train_crnn(x, y, x[:16], y[:16], 3, cfg, log=lambda s: None, pre=pre)
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k


def test_crnn_sized_for_both_window_shapes() -> None:
    for window in (52, 50):
        model = CRNN(10, window=window, channels=8).eval()
        probs, emb = model(torch.zeros(3, window, 8))
        assert probs.shape == (3, 10) and emb.shape == (3, 64)
        assert model.steps == 6


def test_in_graph_hudgins_features_match_the_baseline_features(myo_root: Path,
                                                               tmp_path: Path) -> None:
    """The CRNN's Hudgins skip (torch, and the same computation exported to ONNX and run by
    onnxruntime) computes, from the normalised input, exactly the baseline's numpy counts:
    both map the same input back to signal units with the same float32 operations, so the
    ZC/SSC comparisons see identical values on any CPU. MAV and WL are sums, equal to
    float rounding (the order of a sum may differ)."""
    import onnxruntime as ort

    from edge.preprocess import feature_input, fit_normalisation
    from export.onnx_export import export_crnn

    ds = load_dataset(myo_root, persons=["Female0"])
    pre0 = PreprocessConfig.for_mode("raw")
    xr, y, _ = windows_of(ds.recordings, pre0, stride=40)
    pre = fit_normalisation(xr, pre0)
    x = network_input(xr, pre)
    cfg = TrainConfig(epochs=1, batch_size=64, hudgins_skip=True)
    model, _ = train_crnn(x, y, x[:0], y[:0], 7, cfg, log=lambda s: None, fixed_epochs=1,
                          pre=pre)
    ref = feature_input(xr, pre)
    c = xr.shape[2]

    class Features(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            f = model.hudgins(x)
            return f, f

    feats = Features()
    feats.window, feats.channels = model.window, model.channels  # what export_crnn reads
    fpath = export_crnn(feats, tmp_path / "features.onnx")  # type: ignore[arg-type]
    fsess = ort.InferenceSession(str(fpath), providers=["CPUExecutionProvider"])
    with torch.inference_mode():
        in_torch = model.hudgins(torch.from_numpy(x)).numpy()
    in_onnx = fsess.run(None, {"emg": x})[0]
    w = xr.shape[1]                      # counts are stored per sample: count / w
    for ours in (in_torch, in_onnx):
        np.testing.assert_array_equal(np.rint(ours[:, c:3 * c] * w),
                                      np.rint(ref[:, c:3 * c] * w))
        np.testing.assert_allclose(ours[:, :c], ref[:, :c], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(ours[:, 3 * c:], ref[:, 3 * c:], rtol=1e-5, atol=1e-5)
    # The counts are not trivially equal: the windows cross zero and change slope.
    assert ref[:, c:3 * c].std() > 0.01
    # The features are standardised with training statistics before the dense layers.
    assert np.allclose(model.feat_mean.numpy(), in_torch.mean(axis=0), rtol=0.2, atol=0.05)
    path = export_crnn(model, tmp_path / "h.onnx")
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    probs = sess.run(["probs"], {"emg": x[:64]})[0]
    ref_p = model(torch.from_numpy(x[:64]))[0].detach().numpy()
    assert np.allclose(probs, ref_p, atol=1e-4)


def test_orientation_augmentation_wears_windows_in_all_sixteen_ways() -> None:
    from edge.orientation import orientation_permutations

    perms = orientation_permutations(8)
    assert perms.shape == (16, 8) and len({tuple(p) for p in perms}) == 16
    assert all(sorted(p) == list(range(8)) for p in perms)
    assert TrainConfig().orientation_augment is False     # off: docs/orientation.md
    # It changes what the network learns from (and stays reproducible).
    rng = np.random.default_rng(0)
    x = rng.standard_normal((96, 52, 8)).astype(np.float32)
    y = rng.integers(0, 3, 96)
    pre = PreprocessConfig.for_mode("raw").with_constants([0.0] * 8, [1.0] * 8)
    runs = [train_crnn(x, y, x[:0], y[:0], 3, TrainConfig(epochs=1, batch_size=32,
                                                          orientation_augment=aug),
                       log=lambda s: None, fixed_epochs=1, pre=pre)[0]
            for aug in (True, True, False)]
    sd = [r.state_dict() for r in runs]
    assert all(torch.equal(v, sd[1][k]) for k, v in sd[0].items())
    assert not all(torch.equal(v, sd[2][k]) for k, v in sd[0].items())

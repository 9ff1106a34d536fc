import json
from pathlib import Path

import numpy as np
import pytest
from _synthetic import make_synthetic_dataset

from vfe.evaluate import accuracy_report, evaluate, prior_distances, retrieval, summary_line

REPO = Path(__file__).resolve().parents[1]


def test_retrieval_perfect_and_own_object_excluded():
    # 2 classes x 2 objects x 2 views; classes far apart
    feats = np.array([[0.0], [0.1], [0.2], [0.3], [10.0], [10.1], [10.2], [10.3]])
    labels = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    objects = np.array([0, 0, 1, 1, 2, 2, 3, 3])
    r = retrieval(feats, labels, objects)
    assert r["mAP"] == pytest.approx(1.0) and r["AUC"] == pytest.approx(1.0)
    assert r["queries"] == 8 and r["own_object_excluded"]


def test_retrieval_average_precision_by_hand():
    # query 0 (class 0); gallery after excluding its own object: items 1 (cls 1), 2 (cls 0), 3 (cls 1)
    feats = np.array([[0.0], [1.0], [2.0], [3.0]])
    labels = np.array([0, 1, 0, 1])
    objects = np.arange(4)
    r = retrieval(feats, labels, objects)
    # q0: ranking 1(x) 2(v) 3(x) -> AP = 1/2; q1: 0 or 2 at dist 1 (stable order: 0 (x), 2 (x)), 3 (v) -> 1/3
    # q2: 1 (x) and 3 (x) at dist 1, then 0 (v) -> 1/3; q3: 2 (x), 1 (v) -> 1/2
    assert r["mAP"] == pytest.approx((0.5 + 1 / 3 + 1 / 3 + 0.5) / 4)


def test_retrieval_without_relevant_items():
    r = retrieval(np.zeros((2, 3)), np.array([0, 1]), np.array([0, 1]))
    assert r["queries"] == 0 and r["mAP"] is None


def test_accuracy_and_prior_distances():
    rep = accuracy_report(np.array([0, 0, 1, 1]), np.array([0, 1, 1, 1]), ["a", "b"])
    assert rep["accuracy"] == 0.75 and rep["per_class"] == {"a": 0.5, "b": 1.0}
    assert rep["confusion"] == [[1, 1], [0, 2]]
    # object-level bootstrap: objects all right or all wrong -> the interval spans object rates
    true = np.zeros(40, dtype=np.int64)
    pred = np.repeat([0, 0, 0, 1], 10)  # 4 objects of 10 views, one wrong
    rep = accuracy_report(true, pred, ["a", "b"], groups=np.repeat(np.arange(4), 10))
    lo, hi = rep["ci95_objects"]
    assert rep["accuracy"] == 0.75 and lo <= 0.75 <= hi and lo >= 0.0 and hi == 1.0
    # more objects, same accuracy: a narrower interval
    rep2 = accuracy_report(np.zeros(400, dtype=np.int64), np.tile(pred, 10), ["a", "b"],
                           groups=np.repeat(np.arange(40), 10))
    assert rep2["ci95_objects"][1] - rep2["ci95_objects"][0] < hi - lo
    assert accuracy_report(true, pred, ["a", "b"], groups=np.zeros(40))["ci95_objects"] is None
    d = prior_distances(np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 2.0]]))
    assert d["euclidean"][0][1] == pytest.approx(5.0)
    assert d["cosine"][1][2] == pytest.approx(0.8)


def test_evaluate_end_to_end_with_baseline(tmp_path, caplog):
    from vfe.classifier import load_classifier, train_classifier
    from vfe.train import load_config, train

    data = tmp_path / "syn.npz"
    make_synthetic_dataset(n_classes=3, models_per_class=2, test_per_class=2, views=4).save(data)
    out = tmp_path / "run"
    cfg = load_config(REPO / "configs/vae/tiny.yaml", [f"data.path={data}", f"train.out_dir={out}",
                                                       "train.num_threads=1", "train.epochs=2"])
    train(cfg)
    clf = train_classifier(str(data), "full", str(tmp_path / "clf"), epochs=2, batch_size=8, progress=False,
                           model_overrides=cfg["model"])
    assert 0.0 <= clf["test_accuracy"] <= 1.0 and (tmp_path / "clf" / "model.pt").is_file()
    # the classifier trains without the validation models and reports their accuracy: one of each
    # class's two train models is held out, 3 models × 4 clean views
    assert clf["val_samples"] == 12 and 0.0 <= clf["val_accuracy"] <= 1.0 and clf["train_samples"] == 12
    assert clf["model_overrides"] == cfg["model"]  # the metrics say which network was trained
    assert load_classifier(tmp_path / "clf" / "model.pt").input == "full"
    res = evaluate(out / "last.pt", data, out=tmp_path / "eval", baselines={"full": tmp_path / "clf" / "model.pt"},
                   precision="fp32")
    assert res["samples"] == 3 * 2 * 4 and res["models"] == 6 and res["precision"] == "fp32"
    assert res["retrieval"]["queries"] == 24 and 0 < res["retrieval"]["mAP"] <= 1
    saved = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    for key in ("mle", "retrieval", "prior_distances", "reconstruction_iou", "baselines", "viewpoint_accuracy"):
        assert key in saved
    assert saved["baselines"]["full"]["input"] == "full"
    rec = saved["reconstruction_iou"]
    from vfe.evaluate import RECON_THRESHOLDS

    # no threshold in the checkpoint: the paper's 0.5, and the mean is the by_threshold entry at 0.5
    assert rec["threshold"] == 0.5 and rec["threshold_source"] == "default"
    assert set(rec["by_threshold"]) == {str(t) for t in RECON_THRESHOLDS}
    assert rec["by_threshold"]["0.5"] == pytest.approx(rec["mean"])
    assert all(0.0 <= v <= 1.0 for v in rec["by_threshold"].values())
    from vfe.dataset import VoxelDataset
    from vfe.protocol import centre_translation, test_samples

    ds = VoxelDataset.load(data)
    idx = test_samples(ds, "test")
    true_occ = ds.full_shapes(idx, translation=centre_translation(ds)).reshape(len(idx), -1).sum(1).mean()
    assert rec["occupied_true_mean"] == pytest.approx(float(true_occ))
    assert 0 <= rec["occupied_predicted_mean"] <= 32**3
    # the μ^{sC} form: same samples, its own predictions and per-object column, a paired difference to the MLE
    sc = saved["mle_sC"]
    assert 0.0 <= sc["accuracy"] <= 1.0 and len(saved["predictions"]["mle_sC"]) == 24
    assert np.isclose(sc["minus_mle"]["accuracy_difference"], sc["accuracy"] - saved["mle"]["accuracy"])
    assert "mle_sC_accuracy" in saved["objects"][0]
    # per test object: every method's accuracy over the object's views, consistent with the totals
    objs = saved["objects"]
    assert len(objs) == 6 and all(o["views"] == 4 for o in objs)
    assert np.isclose(np.mean([o["mle_accuracy"] for o in objs]), saved["mle"]["accuracy"])
    assert np.isclose(np.mean([o["baseline_full_accuracy"] for o in objs]), saved["baselines"]["full"]["accuracy"])
    assert len(saved["predictions"]["baseline_full"]) == 24
    line = summary_line(saved)
    assert 0 <= line["objects_mle_below_half_also_full"] <= line["objects_mle_below_half"] <= 6
    assert 0.0 <= line["wrong_views_share_in_those_objects"] <= 1.0
    for png in ("confusion.png", "confusion_full.png", "prior_distances.png", "pr_curve.png"):
        assert (tmp_path / "eval" / png).stat().st_size > 1000
    with pytest.raises(FileNotFoundError, match="does not exist"):
        evaluate(tmp_path / "nope.pt", data)
    # --split val: the clean views of the held-out train models only (vfe.splits)
    from vfe.dataset import VoxelDataset
    from vfe.splits import holdout_models

    ds = VoxelDataset.load(data)
    import logging

    with caplog.at_level(logging.WARNING, logger="vfe.evaluate"):
        val = evaluate(out / "last.pt", data, split="val", precision="fp32")
        trained_on = [r.message for r in caplog.records if "not a held-out score" in r.message]
        evaluate(out / "last.pt", data, split="val_shift", precision="fp32", max_samples=4)
        warned = [r.message for r in caplog.records if "not a held-out score" in r.message]
    # the split this run held out: no warning; the other held-out split: a warning naming both
    held = "none (data.val: test)" if cfg["data"]["val"] == "test" else "val"
    assert (len(trained_on), len(warned)) == ((0, 1) if held == "val" else (1, 2))
    assert f"held out {held} in training, not val_shift" in warned[-1]
    tr = ds.indices("train")
    assert val["samples"] == 12 and val["models"] == len(holdout_models(ds.model_index[tr], ds.label_class[tr]))
    # --compare-to: the same checkpoint against its own metrics.json is a zero paired difference
    from vfe.evaluate import main

    assert main(["--checkpoint", str(out / "last.pt"), "--data", str(data), "--out", str(tmp_path / "eval2"),
                 "--compare-to", str(tmp_path / "eval" / "metrics.json"), "--precision", "fp32"]) == 0
    again = json.loads((tmp_path / "eval2" / "metrics.json").read_text())
    assert again["precision"] == "fp32"
    paired = again["paired"]
    assert paired["mle_accuracy_difference"] == 0.0 and paired["samples_that_differ"] == 0
    # scripts/bundle_checkpoint.py --recon-threshold val: chosen on the validation split (val.json), stored
    # in the checkpoint, and the test evaluation reports its IoU there (0.5's stays in by_threshold)
    import importlib.util
    import shutil

    from vfe.evaluate import choose_recon_threshold

    spec = importlib.util.spec_from_file_location("bundle_checkpoint", REPO / "scripts" / "bundle_checkpoint.py")
    bundle = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bundle)
    dest = tmp_path / "bundled"
    dest.mkdir()
    shutil.copy(out / "last.pt", dest / "model.pt")
    t = bundle.set_recon_threshold(dest, "val", str(data))
    val_json = json.loads((dest / "val.json").read_text())
    assert val_json["split"] == "val" and t == choose_recon_threshold(val_json["reconstruction_iou"]["by_threshold"])
    tested = evaluate(dest / "model.pt", data, precision="fp32")["reconstruction_iou"]
    assert tested["threshold"] == t and tested["threshold_source"].startswith("val: ")
    assert tested["mean"] == pytest.approx(tested["by_threshold"][str(t)])
    assert tested["by_threshold"]["0.5"] == pytest.approx(rec["mean"])
    assert tested["occupied_predicted_by_threshold"][str(t)] == pytest.approx(tested["occupied_predicted_mean"])
    assert summary_line({**saved, "reconstruction_iou": tested})["reconstruction_iou_threshold"] == t
    # a failed validation run (here: a missing data file) leaves model.pt and its threshold as they were
    before = (dest / "model.pt").read_bytes()
    with pytest.raises(FileNotFoundError):
        bundle.set_recon_threshold(dest, "val", str(tmp_path / "missing.npz"))
    assert (dest / "model.pt").read_bytes() == before
    assert sorted(p.name for p in dest.iterdir()) == ["model.pt", "val.json"]  # no temporary copy left
    assert bundle.set_recon_threshold(dest, "0.35", str(data)) == 0.35
    from vfe.checkpoint import load_checkpoint

    assert load_checkpoint(dest / "model.pt")["meta"]["recon_threshold"] == 0.35


def test_paired_difference_over_objects():
    from types import SimpleNamespace

    from vfe.evaluate import paired_difference

    ds = SimpleNamespace(label_class=np.zeros(40, dtype=np.int64), model_index=np.repeat(np.arange(8), 5))
    sample = list(range(40))
    ref = {"checkpoint": "a", "predictions": {"sample": sample, "mle": [0] * 40}}
    new = {"predictions": {"sample": sample, "mle": [1] * 5 + [0] * 35}}  # object 0 now wrong
    d = paired_difference(new, ref, ds)
    assert d["mle_accuracy_difference"] == pytest.approx(-5 / 40) and d["samples_that_differ"] == 5
    lo, hi = d["ci95_objects"]
    assert lo < -5 / 40 < hi <= 0.0
    assert paired_difference(ref, ref, ds)["ci95_objects"] == [0.0, 0.0]
    with pytest.raises(ValueError, match="same samples"):
        paired_difference({"predictions": {"sample": sample[:-1], "mle": [0] * 39}}, ref, ds)
    with pytest.raises(ValueError, match="no per-sample predictions"):
        paired_difference({"mle": {}}, ref, ds)


def test_per_object_table_by_hand():
    from vfe.evaluate import per_object

    ds = make_synthetic_dataset(n_classes=2, models_per_class=1, test_per_class=1, views=2)
    labels = np.array([0, 0, 1, 1, 1])
    objects = np.array([1, 1, 3, 3, 3])
    preds = {"sample": [0, 1, 2, 3, 4], "mle": [0, 1, 0, 0, 1], "baseline_b": [0, 0, 1, 0, 1]}
    rows = per_object(preds, labels, objects, ds)
    assert [r["class"] for r in rows] == [ds.classes[0], ds.classes[1]]
    assert rows[0]["object"] == ds.meta["models"][1] and rows[0]["views"] == 2
    assert rows[0]["mle_accuracy"] == 0.5 and rows[0]["baseline_b_accuracy"] == 1.0
    assert np.isclose(rows[1]["mle_accuracy"], 1 / 3) and np.isclose(rows[1]["baseline_b_accuracy"], 2 / 3)
    assert rows[0]["mle_confused_with"] == ds.classes[1] and rows[1]["mle_confused_with"] == ds.classes[0]


def test_baseline_arguments():
    import argparse

    from vfe.evaluate import parse_baselines

    ap = argparse.ArgumentParser()
    assert parse_baselines(ap, ["full=a/model.pt", "s=b=c.pt"]) == {"full": "a/model.pt", "s": "b=c.pt"}
    for bad in ("nodelimiter", "=x.pt", "name="):
        with pytest.raises(SystemExit):
            parse_baselines(ap, [bad])


def test_instance_classes_by_name_and_skip():
    from vfe.evaluate import instance_classes

    ds = make_synthetic_dataset(n_classes=3, models_per_class=2, test_per_class=1, views=2)
    names = list(ds.meta["instances"])
    cls, why = instance_classes(names, ds)
    assert why == "" and len(cls) == len(names)
    tr = ds.indices("train")
    for k, c in zip(ds.label_instance[tr], ds.label_class[tr]):
        assert cls[k] == c
    # another order maps by name
    rev, _ = instance_classes(names[::-1], ds)
    np.testing.assert_array_equal(rev, cls[::-1])
    none, why = instance_classes(names + ["not_a_model"], ds)
    assert none is None and "not_a_model" in why
    none, why = instance_classes(None, ds)
    assert none is None and "no instance names" in why


def test_voxnet_reference_classifier(tmp_path):
    from vfe.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
    from vfe.classifier import VoxNet, load_classifier, train_classifier

    data = tmp_path / "syn.npz"
    ds = make_synthetic_dataset(n_classes=3, models_per_class=2, test_per_class=1, views=2)
    ds.save(data)
    m = train_classifier(str(data), "full", str(tmp_path / "vox"), epochs=1, batch_size=4, progress=False,
                         arch="voxnet")
    assert m["arch"] == "voxnet" and 0.0 <= m["test_accuracy"] <= 1.0
    clf = load_classifier(tmp_path / "vox" / "model.pt")
    assert isinstance(clf.model, VoxNet) and clf.input == "full"
    assert clf.predict(ds.full_shapes(ds.indices("test"))).shape == (len(ds.indices("test")),)
    with pytest.raises(ValueError, match="arch 'vfe' only"):
        train_classifier(str(data), "full", str(tmp_path / "x"), epochs=1, arch="voxnet",
                         model_overrides={"enc_hidden": 64})
    with pytest.raises(ValueError, match="arch must be one of"):
        train_classifier(str(data), "full", str(tmp_path / "x"), epochs=1, arch="resnet")
    # a checkpoint whose weights do not fit its architecture is a clear CheckpointError
    state = load_checkpoint(tmp_path / "vox" / "model.pt")
    state["arch"] = "vfe"
    save_checkpoint(tmp_path / "bad.pt", state)
    with pytest.raises(CheckpointError, match="bad.pt"):
        load_classifier(tmp_path / "bad.pt")


def test_choose_recon_threshold_takes_the_best_iou_and_ties_go_to_one_half():
    from vfe.evaluate import choose_recon_threshold

    assert choose_recon_threshold({"0.2": 0.41, "0.3": 0.44, "0.5": 0.40}) == 0.3
    assert choose_recon_threshold({"0.1": 0.40, "0.4": 0.40, "0.5": 0.39}) == 0.4
    assert choose_recon_threshold({"0.2": 0.3, "0.5": 0.3}) == 0.5
    with pytest.raises(ValueError, match="empty"):
        choose_recon_threshold({})


def test_reconstruction_ious_match_thresholded_reconstruct_in_chunks():
    """Chunked decoding gives the IoU and counts of thresholding the whole batch at once."""
    import vfe
    from vfe.evaluate import iou, reconstruction_ious

    enc = vfe.load_encoder("procedural", precision="fp32")
    rng = np.random.default_rng(0)
    views = np.zeros((5, 32, 32, 32), bool)
    views[:, 8:20, 8:22, 4:26] = True
    views &= rng.random(views.shape) < 0.7
    full = np.zeros_like(views)
    full[:, 6:24, 6:24, 4:28] = True
    ious, counts = reconstruction_ious(enc, views, full, thresholds=(0.2, 0.5), chunk=2)
    probs = enc.reconstruct(views)
    for t in (0.2, 0.5):
        assert np.allclose(ious[t], iou(probs >= t, full))
        assert np.array_equal(counts[t], (probs >= t).reshape(5, -1).sum(1))
    assert np.all(counts[0.2] >= counts[0.5])


def _load_script(name):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, REPO / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_near_duplicates_iou_by_brute_force_and_a_copied_model_is_found(tmp_path):
    from vfe.dataset import pack_grids

    nd = _load_script("near_duplicates")
    rng = np.random.default_rng(3)
    grid = 8
    bank = rng.random((37, grid, grid, grid)) < 0.3
    query = rng.random((5, grid, grid, grid)) < 0.3
    query[2] = bank[29]  # an exact copy
    best, arg = nd.nearest(pack_grids(query), pack_grids(bank), grid, chunk=10)  # chunks cross the copy
    q, b = query.reshape(5, -1), bank.reshape(37, -1)
    ious = (q[:, None] & b[None]).sum(-1) / (q[:, None] | b[None]).sum(-1)
    np.testing.assert_allclose(best, ious.max(1), rtol=1e-6)
    np.testing.assert_array_equal(arg, ious.argmax(1))
    assert best[2] == 1.0 and arg[2] == 29

    ds = make_synthetic_dataset(n_classes=3, models_per_class=6, test_per_class=1, views=4)
    res = nd.study(ds, {}, fraction=0.2, seed=0)
    assert res["splits"]["val"]["models"] == 3 and res["splits"]["test"]["models"] == 3
    for rep in res["splits"].values():
        # boxes of one class differ by a voxel of jitter: the nearest training box is of the same class
        assert rep["nn_full_shape_accuracy"] == 1.0
    # with a predictions file: the views are binned by their object's nn_iou, and every view is counted
    val = res["splits"]["val"]
    from vfe.splits import split_indices

    idx = split_indices(ds, "val", 0.2, 0)
    idx = idx[~ds.noisy[idx]]
    pred = ds.label_class[idx].copy()
    pred[:4] = (pred[:4] + 1) % 3  # 4 wrong views
    pfile = tmp_path / "val_metrics.json"
    pfile.write_text(json.dumps({"predictions": {"sample": idx.tolist(), "mle": pred.tolist()}}))
    rep = nd.study(ds, {"val": str(pfile)}, fraction=0.2, seed=0)["splits"]["val"]
    assert rep["nn_iou"] == val["nn_iou"]
    assert sum(b["views"] for b in rep["mle_by_nn_iou"]) == len(idx)
    assert rep["mle_accuracy"] == pytest.approx(1 - 4 / len(idx), abs=1e-4)
    pfile.write_text(json.dumps({"predictions": {"sample": [int(ds.indices("test")[0])], "mle": [0]}}))
    with pytest.raises(ValueError, match="not all in the val split"):
        nd.study(ds, {"val": str(pfile)}, fraction=0.2, seed=0)
    # --holdout tail: the highest-numbered train models of each class, by the number ending their name
    names = [f"c{i % 7}/train/c_{1000 - i:04d}" for i in range(len(ds.meta["models"]))]
    ds.meta["models"] = names
    held = nd.tail_holdout(ds, 0.2)
    train = ds.indices("train")
    for c in np.unique(ds.label_class[train]):
        ms = np.unique(ds.model_index[train][ds.label_class[train] == c])
        want = ms[np.argsort([-int(names[m][-4:]) for m in ms], kind="stable")][:len(held) // 3]
        np.testing.assert_array_equal(np.intersect1d(held, ms), np.sort(want))
    tail = nd.study(ds, {}, fraction=0.2, seed=0, held=held)
    assert tail["splits"]["val"]["model"] == held.tolist() and tail["train_models"] == res["train_models"]
    ds.meta["models"] = [n.replace("c_", "c_x") + "y" for n in names]
    with pytest.raises(ValueError, match="no catalogue number"):
        nd.tail_holdout(ds, 0.2)


def test_viewpoint_labels_map_into_a_finer_checkpoints_bins():
    """A 24-view checkpoint scored on 12-view data: data view v (azimuth 2πv/12) is the model's view
    2v; a count that does not nest has no exact correspondence (None: the metric is skipped)."""
    from vfe.evaluate import viewpoint_labels_for

    labels = np.arange(12)
    assert np.array_equal(viewpoint_labels_for(labels, 12, 24), 2 * labels)
    assert np.array_equal(viewpoint_labels_for(labels, 12, 12), labels)
    assert viewpoint_labels_for(labels, 24, 12) is None
    assert viewpoint_labels_for(labels, 12, 18) is None


def test_class_mix_accuracy_reweights_per_class_accuracies(tmp_path, capsys):
    cma = _load_script("class_mix_accuracy")
    per_class = {c: 1.0 for c in cma.MODELNET10_TEST}
    per_class["bathtub"] = 0.0  # 50 of the split's 908 models
    assert cma.reweighted(per_class, cma.MODELNET10_TEST) == pytest.approx(1 - 50 / 908)
    report = tmp_path / "metrics.json"
    report.write_text(json.dumps({"mle": {"accuracy": 0.9, "mean_class_accuracy": 0.9, "per_class": per_class}}))
    assert cma.main([str(report)]) == 0
    assert f"test-mix weighted {100 * (1 - 50 / 908):.2f} %" in capsys.readouterr().out
    per_class["desk"] = None  # vfe.evaluate's null: a class without views
    report.write_text(json.dumps({"mle": {"accuracy": 0.9, "mean_class_accuracy": 0.9, "per_class": per_class}}))
    with pytest.raises(SystemExit, match=r"metrics.json: not a vfe.evaluate report .*no accuracy for \['desk'\]"):
        cma.main([str(report)])


def test_class_variance_probe_fits_and_scores_diagonal_priors():
    """scripts/class_variance_probe.py: identity variances give log N(μ; μ_c, I) exactly
    (vfe.model.gaussian_class_loglik); per-class ML variances recover the spread of each class, and on
    classes of unequal spread they classify better than Σ = I; bad shapes and modes are refused."""
    import numpy as np
    import torch

    from vfe.model import gaussian_class_loglik

    cvp = _load_script("class_variance_probe")
    rng = np.random.default_rng(0)
    means = np.array([[0.0, 0.0], [2.5, 0.0]])
    scale = np.array([[0.3, 0.3], [2.0, 2.0]])  # a tight class beside a wide one
    y = rng.integers(0, 2, 4000)
    mu = means[y] + rng.normal(size=(4000, 2)) * scale[y]
    ident = cvp.diag_gaussian_loglik(mu, means, cvp.fit_variances(mu, y, means, "identity"))
    ref = gaussian_class_loglik(torch.from_numpy(mu), torch.from_numpy(means)).double().numpy()
    np.testing.assert_allclose(ident, ref, rtol=1e-5, atol=1e-4)
    var = cvp.fit_variances(mu, y, means, "per_class")
    np.testing.assert_allclose(np.sqrt(var), scale, rtol=0.08)
    shared = cvp.fit_variances(mu, y, means, "shared")
    assert np.allclose(shared[0], shared[1])
    acc = {m: (cvp.diag_gaussian_loglik(mu, means, cvp.fit_variances(mu, y, means, m)).argmax(1) == y).mean()
           for m in ("identity", "per_class")}
    assert acc["per_class"] > acc["identity"] + 0.03
    with pytest.raises(ValueError, match="mode"):
        cvp.fit_variances(mu, y, means, "full")
    with pytest.raises(ValueError, match=r"classes \[1\]"):
        cvp.fit_variances(mu[y == 0], y[y == 0], means, "per_class")
    with pytest.raises(ValueError, match="must agree"):
        cvp.diag_gaussian_loglik(mu, means, var[:, :1])


def test_classifier_ema_is_a_shadow_copy_of_the_same_training(tmp_path):
    """--ema: the trained weights are those of a run without it (one run gives the paired comparison);
    the average is updated every step (a decay near 0 gives the last weights) and saved, loadable."""
    import torch

    from vfe.checkpoint import load_checkpoint
    from vfe.classifier import load_classifier, train_classifier

    data = tmp_path / "syn.npz"
    ds = make_synthetic_dataset(n_classes=3, models_per_class=2, test_per_class=1, views=2)
    ds.save(data)
    kw = dict(epochs=2, batch_size=4, progress=False, arch="voxnet", val_fraction=None)
    plain = train_classifier(str(data), "full", str(tmp_path / "plain"), **kw)
    m = train_classifier(str(data), "full", str(tmp_path / "ema"), ema=0.9, **kw)
    assert plain["ema"] is None and not (tmp_path / "plain" / "model_ema.pt").exists()
    a, b = (load_checkpoint(tmp_path / d / "model.pt")["model"] for d in ("plain", "ema"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert m["test_accuracy"] == plain["test_accuracy"]
    steps = sum(len(range(0, len(ds.indices("train")[~ds.noisy[ds.indices("train")]]), 4)) for _ in range(2))
    assert m["ema"]["decay"] == 0.9 and m["ema"]["steps"] == steps and 0.0 <= m["ema"]["test_accuracy"] <= 1.0
    e = load_checkpoint(tmp_path / "ema" / "model_ema.pt")["model"]
    assert any(not torch.equal(b[k], e[k]) for k in b if b[k].is_floating_point())
    load_classifier(tmp_path / "ema" / "model_ema.pt")
    em = load_checkpoint(tmp_path / "ema" / "model_ema.pt")["metrics"]
    assert em["weights"] == "ema" and em["test_accuracy"] == m["ema"]["test_accuracy"]
    train_classifier(str(data), "full", str(tmp_path / "ema"), **kw)  # the same folder without --ema
    assert not (tmp_path / "ema" / "model_ema.pt").exists()
    train_classifier(str(data), "full", str(tmp_path / "last"), ema=1e-9, **kw)
    last, e = (load_checkpoint(tmp_path / "last" / n)["model"] for n in ("model.pt", "model_ema.pt"))
    assert all(torch.allclose(last[k].float(), e[k].float(), atol=1e-6) for k in last if k.endswith("weight"))
    with pytest.raises(ValueError, match="ema must be a decay"):
        train_classifier(str(data), "full", str(tmp_path / "x"), ema=1.0, **kw)


def test_classifier_cutout_changes_training_and_is_recorded(tmp_path, capsys):
    """--augment-cutout: the training views lose a patch (other weights than a run without it, the same
    seed), the fraction is in metrics.json; a full-shape input and a fraction outside [0, 1) are refused."""
    import json

    import torch

    from vfe.checkpoint import load_checkpoint
    from vfe.classifier import main as classifier_main
    from vfe.classifier import train_classifier

    data = tmp_path / "syn.npz"
    make_synthetic_dataset(n_classes=3, models_per_class=2, test_per_class=1, views=2).save(data)
    kw = dict(epochs=1, batch_size=4, progress=False, arch="voxnet", val_fraction=None)
    train_classifier(str(data), "single", str(tmp_path / "plain"), **kw)
    m = train_classifier(str(data), "single", str(tmp_path / "cut"), augment_cutout=0.5, **kw)
    assert m["augment_cutout"] == 0.5
    assert json.loads((tmp_path / "cut" / "metrics.json").read_text())["augment_cutout"] == 0.5
    a, b = (load_checkpoint(tmp_path / d / "model.pt")["model"] for d in ("plain", "cut"))
    assert any(not torch.equal(a[k], b[k]) for k in a if a[k].is_floating_point())
    with pytest.raises(ValueError, match="augment_cutout removes a patch of a single view"):
        train_classifier(str(data), "full", str(tmp_path / "x"), augment_cutout=0.5, **kw)
    with pytest.raises(SystemExit):
        classifier_main(["--data", str(data), "--input", "single", "--out", str(tmp_path / "y"),
                         "--augment-cutout", "1.0"])
    assert "--augment-cutout must be in [0, 1) (0 = off), got 1.0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        classifier_main(["--data", str(data), "--input", "full", "--out", str(tmp_path / "z"),
                         "--augment-cutout", "0.5"])
    assert "--input full has none" in capsys.readouterr().err

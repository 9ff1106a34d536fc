"""scripts/compare_classifiers.py: refuses a classifier that trained on the split it is to be scored on."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import compare_classifiers  # noqa: E402


def _fake_model(folder: Path, val_split: str | None, val_seed: int = 0) -> Path:
    folder.mkdir()
    (folder / "metrics.json").write_text(json.dumps({"val_split": val_split, "val_fraction": 0.1,
                                                     "val_seed": val_seed}))
    model = folder / "model.pt"
    model.write_bytes(b"not read: the split check comes first")
    return model


def test_held_out_split_is_checked_before_anything_is_loaded(tmp_path, capsys):
    a, b = _fake_model(tmp_path / "a", "val"), _fake_model(tmp_path / "b", "val_shift")
    assert compare_classifiers.held_out(a) == {"split": "val", "fraction": 0.1, "seed": 0}
    assert compare_classifiers.held_out(tmp_path / "missing" / "model.pt") is None
    with pytest.raises(SystemExit) as exc:
        compare_classifiers.main(["--data", str(tmp_path / "none.npz"), "--split", "val_shift",
                                  "--a", str(a), "--b", str(b)])
    assert exc.value.code == 2 and "held out 'val', not --split 'val_shift'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        compare_classifiers.main(["--data", "x", "--a", str(tmp_path / "nope.pt"), "--b", str(b)])
    assert "is not a file" in capsys.readouterr().err


def test_a_model_that_held_nothing_out_or_another_draw_is_refused(tmp_path, capsys):
    whole, b = _fake_model(tmp_path / "whole", None), _fake_model(tmp_path / "b", "val")
    other = _fake_model(tmp_path / "other", "val", val_seed=7)
    for a, message in ((whole, "held nothing out"), (other, "different draws of 'val'")):
        with pytest.raises(SystemExit) as exc:
            compare_classifiers.main(["--data", str(tmp_path / "none.npz"), "--split", "val",
                                      "--a", str(a), "--b", str(b)])
        assert exc.value.code == 2 and message in capsys.readouterr().err


def test_ensemble_probe_of_two_seeds_and_of_one_model_twice(tmp_path, capsys):
    """scripts/ensemble_probe.py: a model ensembled with itself scores as the model (its errors all shared);
    two seeds' accuracies are each model's own (as predict() scores them); a model trained on the split,
    or a single model, is refused."""
    import ensemble_probe
    import numpy as np
    from _synthetic import make_synthetic_dataset

    from vfe.classifier import load_classifier, train_classifier
    from vfe.dataset import VoxelDataset
    from vfe.protocol import centre_translation, test_samples

    data = tmp_path / "syn.npz"
    make_synthetic_dataset(n_classes=3, models_per_class=4, test_per_class=1, views=2).save(data)
    kw = dict(epochs=1, batch_size=4, progress=False, arch="voxnet", val_fraction=0.25, val_split="val")
    for s in (0, 1):
        train_classifier(str(data), "single", str(tmp_path / f"s{s}"), seed=s, **kw)
    a, b = tmp_path / "s0" / "model.pt", tmp_path / "s1" / "model.pt"
    out = tmp_path / "ens.json"
    assert ensemble_probe.main(["--data", str(data), "--split", "val", str(a), str(a), "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    acc = res["accuracy"][str(a)]
    assert res["ensemble_accuracy"] == acc and res["all_wrong_share"] == res["any_wrong_share"] == 1 - acc
    assert res["ensemble_vs_best"]["samples_that_differ"] == 0
    capsys.readouterr()
    assert ensemble_probe.main(["--data", str(data), "--split", "val", str(a), str(b)]) == 0
    res = json.loads(capsys.readouterr().out)
    ds = VoxelDataset.load(data)
    idx = test_samples(ds, "val", val_fraction=0.25, val_seed=0)
    grids = ds.single_views(idx, np.full(len(idx), centre_translation(ds)))
    for m in (a, b):
        assert res["accuracy"][str(m)] == float((load_classifier(m).predict(grids) == ds.label_class[idx]).mean())
    assert res["all_wrong_share"] <= res["any_wrong_share"]
    # --evaluation: a vfe.evaluate metrics.json's per-view predictions join the shares (here a's own)
    ev = tmp_path / "metrics.json"
    pred = load_classifier(a).predict(grids)
    ev.write_text(json.dumps({"split": "val", "predictions": {"sample": [int(i) for i in idx],
                                                               "mle": [int(c) for c in pred]}}))
    assert ensemble_probe.main(["--data", str(data), "--split", "val", "--evaluation", str(ev), str(a), str(b)]) == 0
    res2 = json.loads(capsys.readouterr().out)
    assert res2["accuracy"][str(ev)] == res["accuracy"][str(a)]
    assert res2["all_wrong_share"] == res["all_wrong_share"] and res2["any_wrong_share"] == res["any_wrong_share"]
    for bad in ({"predictions": {"sample": [int(i) for i in idx[1:]], "mle": [int(c) for c in pred[1:]]}},
                {"split": "test", "predictions": {"sample": [int(i) for i in idx], "mle": [int(c) for c in pred]}}):
        ev.write_text(json.dumps(bad))
        with pytest.raises(SystemExit) as exc:
            ensemble_probe.main(["--data", str(data), "--split", "val", "--evaluation", str(ev), str(a), str(b)])
        assert exc.value.code == 2 and "of --split 'val' with predictions for every sample" in capsys.readouterr().err
    for argv, message in (([str(a), str(b)], "held out 'val', not --split 'val_shift'"),
                          ([str(a)], "give at least two model files")):
        with pytest.raises(SystemExit) as exc:
            ensemble_probe.main(["--data", str(data), "--split", "val_shift", *argv])
        assert exc.value.code == 2 and message in capsys.readouterr().err

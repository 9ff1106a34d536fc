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

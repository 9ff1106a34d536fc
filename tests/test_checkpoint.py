"""Checkpoint integrity: zip CRCs, the stored weights digest and non-finite weights are all refused."""

import shutil

import pytest
import torch

from vfe.api import bundled_checkpoints, load_encoder
from vfe.checkpoint import CHECKPOINT_FORMAT, CheckpointError, load_checkpoint, save_checkpoint, weights_digest
from vfe.model import VFE, VFEConfig


def _small_state() -> dict:
    torch.manual_seed(0)
    cfg = VFEConfig(z_class=4, z_instance=4, z_viewpoint=2, z_translation=2, n_classes=3, n_instances=2,
                    n_viewpoints=12, n_translations=25, enc_channels=(4, 4, 8, 8, 8, 8, 8, 8, 16), enc_hidden=32,
                    dec_hidden=32, dec_start_channels=16, dec_channels=(8, 8, 8, 8, 8, 8, 4, 4, 1), dropout=0.0,
                    prior_hidden=16)
    return {"model": VFE(cfg).state_dict(), "model_config": cfg.to_dict()}


def test_flipped_bytes_in_bundled_weights_are_refused(tmp_path):
    """The issue's reproduction: 64 flipped bytes inside ``encoder.out.weight`` of modelnet10/model.pt
    used to load silently (accuracy 97 % -> 8 %)."""
    src = bundled_checkpoints()["modelnet10"]
    weight = torch.load(src, weights_only=True)["model"]["encoder.out.weight"]
    raw = bytearray(src.read_bytes())
    start = raw.find(weight.numpy().tobytes())  # the tensor's data record, stored uncompressed
    assert start > 0
    mid = start + weight.numel() * 4 // 2
    raw[mid:mid + 64] = bytes(b ^ 0xFF for b in raw[mid:mid + 64])
    bad = tmp_path / "flipped.pt"
    bad.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match=r"flipped\.pt is corrupt: Bad CRC-32"):
        load_checkpoint(bad)
    with pytest.raises(CheckpointError, match=r"flipped\.pt"):
        load_encoder(bad)
    # the untouched copy still loads: the check costs nothing for a sound file
    shutil.copyfile(src, tmp_path / "ok.pt")
    assert load_encoder(tmp_path / "ok.pt").grid == 32


def test_digest_written_and_checked(tmp_path):
    state = _small_state()
    path = save_checkpoint(tmp_path / "c.pt", state)
    loaded = load_checkpoint(path)
    assert loaded["model_sha256"] == weights_digest(state["model"]) == weights_digest(loaded["model"])
    # weights edited and re-saved by plain torch.save: zip CRCs are fine, the digest is not
    loaded["model"]["encoder.out.weight"][0, 0] += 1.0
    torch.save(loaded, tmp_path / "edited.pt")
    with pytest.raises(CheckpointError, match=r"edited\.pt: weights do not match their stored sha256"):
        load_checkpoint(tmp_path / "edited.pt")
    # save_checkpoint of an edited state writes a fresh digest (a re-bundled or modified checkpoint loads)
    save_checkpoint(tmp_path / "resaved.pt", loaded)
    assert torch.equal(load_checkpoint(tmp_path / "resaved.pt")["model"]["encoder.out.weight"],
                       loaded["model"]["encoder.out.weight"])


def test_old_checkpoints_without_digest_still_load(tmp_path):
    """A checkpoint written before ``model_sha256`` existed (plain ``torch.save``, no digest) loads after
    the CRC and finiteness checks; the bundled checkpoints load whether or not they carry one (the
    `procedural` bundle predates digests, `modelnet10` was re-bundled with one)."""
    state = {**_small_state(), "format": CHECKPOINT_FORMAT}
    torch.save(state, tmp_path / "old.pt")
    loaded = load_checkpoint(tmp_path / "old.pt")
    assert "model_sha256" not in loaded
    assert torch.equal(loaded["model"]["encoder.out.weight"], state["model"]["encoder.out.weight"])
    for name, path in bundled_checkpoints().items():
        stored = load_checkpoint(path).get("model_sha256")
        assert stored is None or stored == weights_digest(load_checkpoint(path)["model"]), name
        assert load_encoder(name).classes


def test_digest_independent_of_order_and_sensitive_to_dtype():
    w = _small_state()["model"]
    assert weights_digest(dict(reversed(list(w.items())))) == weights_digest(w)
    w2 = dict(w, **{"encoder.out.bias": w["encoder.out.bias"].double()})
    assert weights_digest(w2) != weights_digest(w)


@pytest.mark.parametrize("bad_value", [float("nan"), float("inf")])
def test_non_finite_weights_are_refused(tmp_path, bad_value):
    """A diverged (NaN) training must not leave a checkpoint that loads and maps everything to class 0."""
    state = _small_state()
    for name in list(state["model"])[:7]:
        if state["model"][name].is_floating_point():
            state["model"][name] = torch.full_like(state["model"][name], bad_value)
    save_checkpoint(tmp_path / "nan.pt", state)
    with pytest.raises(CheckpointError, match=r"nan\.pt: \d+ of \d+ weight tensors hold NaN or inf \(encoder\."):
        load_encoder(tmp_path / "nan.pt")


def test_non_zip_and_truncated_files(tmp_path):
    raw = save_checkpoint(tmp_path / "c.pt", _small_state()).read_bytes()
    (tmp_path / "trunc.pt").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match=r"trunc\.pt is not a readable torch checkpoint \(not a zip"):
        load_checkpoint(tmp_path / "trunc.pt")
    (tmp_path / "text.pt").write_text("hello")
    with pytest.raises(CheckpointError, match=r"text\.pt is not a readable torch checkpoint"):
        load_checkpoint(tmp_path / "text.pt")

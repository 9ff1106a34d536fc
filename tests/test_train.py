"""Training loop: a tiny run, checkpoints, exact resume, time budget, DDP smoke run, bad inputs."""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from vfe.checkpoint import CheckpointError, load_checkpoint, load_model, save_checkpoint
from vfe.model import VFEConfig
from vfe.train import load_config, main, train

sys.path.insert(0, str(Path(__file__).parent))
from _synthetic import make_synthetic_dataset  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "configs" / "vae" / "tiny.yaml"


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def data_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "synthetic.npz"
    make_synthetic_dataset(n_classes=3, models_per_class=2, test_per_class=1, views=4).save(path)
    return path  # 48 train samples (6 steps of 8), 24 test samples


def _cfg(data_path, out_dir, *extra):
    return load_config(TINY, [f"data.path={data_path}", f"train.out_dir={out_dir}", "train.num_threads=1",
                              *extra])


def _train_rows(out_dir):
    with open(Path(out_dir) / "metrics.csv", newline="") as fh:
        return [r for r in csv.DictReader(fh) if r["kind"] == "train"]


def test_tiny_run_writes_logs_and_checkpoint(data_path, tmp_path):
    out = tmp_path / "run"
    s = train(_cfg(data_path, out))
    assert s["epoch"] == 1 and s["step"] == 6 and s["stopped"] is None
    for name in ("last.pt", "best.pt", "config.yaml", "metrics.csv"):
        assert (out / name).is_file(), name
    assert any((out / "tb").iterdir())
    rows = _train_rows(out)
    assert len(rows) == 6 and all(float(r["rc"]) == float(r["rc"]) for r in rows)
    for k in ("kl_class", "kl_instance", "rg_viewpoint", "bce", "iou"):
        assert rows[0][k] != ""
    ck = load_checkpoint(out / "last.pt")
    assert ck["epoch"] == 1 and ck["step"] == 6 and ck["batch_in_epoch"] == 0
    assert ck["meta"]["classes"] == ["class0", "class1", "class2"]
    assert ck["meta"]["grid"] == 32 and ck["meta"]["views"] == 4 and ck["meta"]["n_instances"] == 6
    assert 0.0 <= ck["metrics"]["val_acc"] <= 1.0
    model, _ = load_model(out / "last.pt")
    assert model.cfg.n_instances == 6 and model.cfg.n_translations == 3 and not model.training


def test_checkpoint_round_trip(tmp_path):
    from vfe.model import VFE

    torch.manual_seed(0)
    cfg = VFEConfig(**load_config(TINY)["model"])
    m = VFE(cfg).eval()
    save_checkpoint(tmp_path / "c.pt", {"model": m.state_dict(), "model_config": cfg.to_dict()})
    m2, state = load_model(tmp_path / "c.pt")
    x = (torch.rand(2, 1, 32, 32, 32) < 0.2).float()
    with torch.no_grad():
        assert torch.equal(m(x)["logits"], m2(x)["logits"])
    assert not list(tmp_path.glob("*.tmp"))  # atomic write leaves no temporary file


@pytest.mark.parametrize("schedule", ["constant", "cosine"])
def test_resume_continues_exactly(data_path, tmp_path, schedule):
    sched = f"train.lr_schedule={schedule}"
    full = tmp_path / "full"
    train(_cfg(data_path, full, "train.epochs=2", sched))
    part = tmp_path / "part"
    s1 = train(_cfg(data_path, part, "train.epochs=2", "train.max_steps=4", sched))  # stops mid-epoch 1
    assert s1["stopped"] == "max_steps" and s1["step"] == 4
    assert load_checkpoint(part / "last.pt")["batch_in_epoch"] == 4
    # the cosine schedule is a function of the global step over the configured epochs; a resumed
    # run must be told the same epochs to continue it exactly
    if schedule == "cosine":
        s2 = train(_cfg(data_path, part, "train.epochs=2", "train.max_steps=6", sched), resume=True)
        s3 = train(_cfg(data_path, part, "train.epochs=2", "train.max_steps=8", sched), resume=True)
        s4 = train(_cfg(data_path, part, "train.epochs=2", sched), resume=True)
        assert (s2["step"], s3["step"], s4["step"], s4["epoch"]) == (6, 8, 12, 2)
        _assert_same_run(full, part)
        return
    s2 = train(_cfg(data_path, part, "train.epochs=1"), resume=True)  # to the end of epoch 1
    assert s2["step"] == 6 and s2["epoch"] == 1
    s3 = train(_cfg(data_path, part, "train.epochs=2", "train.max_steps=8"), resume=True)  # from a boundary
    assert s3["step"] == 8 and s3["epoch"] == 1
    s4 = train(_cfg(data_path, part, "train.epochs=2"), resume=True)
    assert s4["step"] == 12 and s4["epoch"] == 2
    _assert_same_run(full, part)


def _assert_same_run(full, part):
    a, b = _train_rows(full), _train_rows(part)
    assert [r["step"] for r in a] == [r["step"] for r in b]
    for ra, rb in zip(a, b):
        for k in ("loss", "kl", "rc", "rg", "bce"):
            assert float(ra[k]) == pytest.approx(float(rb[k]), rel=1e-5, abs=1e-4), (ra["step"], k)
    sa = load_checkpoint(full / "last.pt")["model"]
    sb = load_checkpoint(part / "last.pt")["model"]
    assert all(torch.allclose(sa[k].float(), sb[k].float(), atol=1e-5) for k in sa)


def test_lr_schedule_values():
    from vfe.train import lr_schedule

    f = lr_schedule({"lr": 1e-3, "lr_min": 1e-5, "lr_schedule": "cosine"}, 100)
    assert f(0) == pytest.approx(1e-3) and f(50) == pytest.approx(0.5 * (1e-3 + 1e-5))
    assert f(100) == pytest.approx(1e-5) and f(1000) == pytest.approx(1e-5)
    assert lr_schedule({"lr": 2e-3, "lr_schedule": "constant"}, 10)(7) == 2e-3
    with pytest.raises(ValueError, match="lr_schedule"):
        lr_schedule({"lr": 1e-3, "lr_schedule": "step"}, 10)


def test_init_from_starts_fresh_with_loaded_weights(data_path, tmp_path):
    a = tmp_path / "a"
    train(_cfg(data_path, a))
    b = tmp_path / "b"
    s = train(_cfg(data_path, b, f"train.init_from={a / 'last.pt'}", "train.lr=0", "train.max_steps=1"))
    assert s["step"] == 1  # a fresh run: step and epoch counted from zero
    wa, wb = load_checkpoint(a / "last.pt")["model"], load_checkpoint(b / "last.pt")["model"]
    convs = [k for k in wa if k.endswith("weight") and wa[k].dim() == 5]
    assert convs and all(torch.equal(wa[k], wb[k]) for k in convs)  # lr 0: the loaded weights unchanged
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        train(_cfg(data_path, tmp_path / "c", f"train.init_from={tmp_path / 'missing.pt'}"))


def test_time_budget_stops_and_saves(data_path, tmp_path):
    out = tmp_path / "budget"
    s = train(_cfg(data_path, out, "train.epochs=5", "train.time_budget_s=0"))
    assert s["stopped"] == "time_budget_s" and s["step"] == 1
    ck = load_checkpoint(out / "last.pt")
    assert ck["epoch"] == 0 and ck["batch_in_epoch"] == 1


def test_holdout_validation_and_subset(data_path, tmp_path):
    s = train(_cfg(data_path, tmp_path / "ho", "data.val=holdout", "data.val_fraction=0.2",
                   "train.max_steps=2"))
    assert s["step"] == 2
    s = train(_cfg(data_path, tmp_path / "sub", "data.train_max_samples=16"))
    assert s["step"] == 2 and s["epoch"] == 1  # 16 samples, batch 8


def test_bad_inputs(data_path, tmp_path):
    with pytest.raises(ValueError, match="unknown config key"):
        load_config(TINY, ["train.epochz=3"])
    with pytest.raises(ValueError, match="unknown VFEConfig keys"):
        load_config(TINY, ["model.z_clas=3"])
    with pytest.raises(ValueError, match="section.key=value"):
        load_config(TINY, ["train.epochs"])
    with pytest.raises(FileNotFoundError):
        load_config(tmp_path / "nope.yaml")
    with pytest.raises(ValueError, match="disagrees with the dataset"):
        train(_cfg(data_path, tmp_path / "x", "model.n_classes=5"))
    with pytest.raises(ValueError, match="augment_mirror must be a probability"):
        train(_cfg(data_path, tmp_path / "x", "train.augment_mirror=1.5"))
    # missing / corrupt checkpoint
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="not a readable"):
        load_checkpoint(bad)
    torch.save({"hello": 1}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="format"):
        load_checkpoint(tmp_path / "foreign.pt")
    # truncated real checkpoint
    out = tmp_path / "run"
    train(_cfg(data_path, out, "train.max_steps=1"))
    raw = (out / "last.pt").read_bytes()
    (tmp_path / "trunc.pt").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "trunc.pt")
    # resuming with another model config
    with pytest.raises(CheckpointError, match="z_class"):
        train(_cfg(data_path, out, "model.z_class=5"), resume=True)
    with pytest.raises(CheckpointError, match="total batch"):
        train(_cfg(data_path, out, "train.batch_size=4"), resume=True)
    # the CLI reports errors with exit code 2
    assert main(["--config", str(TINY), "data.path=" + str(tmp_path / "nothing.npz")]) == 2


def test_ddp_two_cpu_processes(data_path, tmp_path):
    if shutil.which("torchrun") is None:
        pytest.skip("torchrun is not on PATH")
    out = tmp_path / "ddp"
    env = {**os.environ, "VFE_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    # torchrun's own module with this interpreter (a `torchrun` on PATH may belong to another Python)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "vfe.train", "--config", str(TINY),
           f"data.path={data_path}", f"train.out_dir={out}", "train.batch_size=4", "train.max_steps=3"]
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    log = "\n".join(ln for ln in r.stderr.splitlines() if "distributed/run.py" not in ln)
    assert r.returncode == 0, log[:3000] + "\n...\n" + log[-3000:]
    ck = load_checkpoint(out / "last.pt")
    assert ck["world_size"] == 2 and ck["step"] == 3 and len(ck["rng"]["torch"]) == 2
    rows = _train_rows(out)
    assert [int(x["step"]) for x in rows] == [1, 2, 3]


def test_bf16_falls_back_when_unsupported(data_path, tmp_path, monkeypatch):
    import vfe.train as vt

    monkeypatch.setattr(vt, "bf16_supported", lambda: False)
    s = train(_cfg(data_path, tmp_path / "fp32", "train.bf16=true", "train.max_steps=1"))
    assert s["bf16"] is False and s["step"] == 1


def test_mirror_samples_labels_and_involution():
    import numpy as np

    from vfe.train import mirror_samples

    rng = np.random.default_rng(0)
    views = rng.random((4, 6, 6, 6)) < 0.3
    shapes = rng.random((4, 6, 6, 6)) < 0.5
    k, n_views = 2, 12
    labels = {"class": np.array([0, 1, 2, 3]), "instance": np.array([5, 6, 7, 8]),
              "viewpoint": np.array([0, 1, 6, 11]), "translation": np.array([0, 3, 12, 24])}
    flip = np.array([True, True, False, True])
    v2, s2, l2 = mirror_samples(views.copy(), shapes.copy(), labels, flip, n_views, k)
    np.testing.assert_array_equal(v2[0], views[0][:, ::-1, :])  # y (axis 1 of a grid) reversed
    np.testing.assert_array_equal(s2[3], shapes[3][:, ::-1, :])
    np.testing.assert_array_equal(v2[2], views[2])  # not flipped
    assert l2["viewpoint"].tolist() == [0, 11, 6, 1]  # v -> (V - v) mod V
    # t = (dx + k)(2k + 1) + (dy + k): dy -> -dy; 0 = (-2, -2) -> (-2, 2) = 4; 3 = (-2, 1) -> (-2, -1) = 1
    assert l2["translation"].tolist() == [4, 1, 12, 20]
    assert l2["class"].tolist() == labels["class"].tolist()
    assert l2["instance"].tolist() == labels["instance"].tolist()
    v3, s3, l3 = mirror_samples(v2, s2, l2, flip, n_views, k)  # an involution
    np.testing.assert_array_equal(v3, views)
    np.testing.assert_array_equal(s3, shapes)
    assert all(l3[f].tolist() == labels[f].tolist() for f in labels)


def test_resume_with_mirror_augmentation_and_weight_decay(data_path, tmp_path):
    extra = ("train.epochs=2", "train.augment_mirror=0.5", "train.weight_decay=0.01")
    full, part = tmp_path / "full", tmp_path / "part"
    train(_cfg(data_path, full, *extra))
    train(_cfg(data_path, part, *extra, "train.max_steps=4"))
    train(_cfg(data_path, part, *extra), resume=True)
    _assert_same_run(full, part)
    plain = tmp_path / "plain"
    train(_cfg(data_path, plain, "train.epochs=2"))
    a, b = _train_rows(full), _train_rows(plain)
    assert any(float(x["loss"]) != float(y["loss"]) for x, y in zip(a, b))  # the option does something


def test_mirror_labels_match_the_renderer():
    """The mirrored view of viewpoint v looks like the stored view of (V − v) mod V of the same
    object (and its full shape like that view's), far more than the unmirrored one: the label
    mapping of mirror_samples follows the data builder's camera convention."""
    import numpy as np

    from vfe.data import BuildConfig, build_dataset
    from vfe.meshes import procedural
    from vfe.train import mirror_samples

    items = procedural.items(n_per_class=1, test_per_class=0, seed=0)[:4]
    ds = build_dataset(items, BuildConfig(views=12, surface_samples=10_000), workers=0, progress=False)
    idx = np.flatnonzero(~ds.noisy)
    centre = np.full(len(idx), ds.n_translations // 2)
    views, shapes = ds.single_views(idx, translation=centre), ds.full_shapes(idx, translation=centre)
    labels = ds.labels(idx)
    mv, ms, ml = mirror_samples(views.copy(), shapes.copy(), labels, np.ones(len(idx), bool), ds.views,
                                ds.translation_max)

    def iou(a, b):
        return (a & b).sum() / max((a | b).sum(), 1)

    model, vp = ds.model_index[idx], labels["viewpoint"]
    scores = []
    for n in range(len(idx)):
        j = np.flatnonzero((model == model[n]) & (vp == ml["viewpoint"][n]))[0]
        if j != n:  # v = 0 and V/2 map to themselves
            scores.append((iou(mv[n], views[j]), iou(views[n], views[j]), iou(ms[n], shapes[j]),
                           iou(shapes[n], shapes[j])))
    mirrored_view, plain_view, mirrored_shape, plain_shape = np.mean(scores, axis=0)
    assert mirrored_view > 2 * plain_view and mirrored_shape > 1.5 * plain_shape

"""Training loop: a tiny run, checkpoints, exact resume, time budget, DDP smoke run, bad inputs, an
existing run folder, non-finite losses/weights and config validation.

The runs pin ``train.bf16=false`` (``_cfg``): fp32 is deterministic on every CPU, so the bit-exact
resume / init_from / mirror checks hold whatever bf16 "auto" would choose on the test machine."""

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
from vfe.config import ConfigError
from vfe.model import VFEConfig
from vfe.train import NonFiniteError, RunExistsError, load_config, main, train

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
                              "train.bf16=false", *extra])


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


def test_init_from_resamples_viewpoints_to_a_multiple(data_path, tmp_path):
    """A checkpoint of 4-view data warm-starts a run on 8-view data (as 12 -> 24): view 2i keeps old
    view i's prior column, view 2i + 1 gets the mean of old views i and i + 1; every other weight is
    loaded as is. Counts that do not nest, and any other config difference, are refused."""
    from vfe.checkpoint import VIEWPOINT_PRIOR_WEIGHT, resample_viewpoints

    a = tmp_path / "a"
    train(_cfg(data_path, a))
    p8 = tmp_path / "v8.npz"
    make_synthetic_dataset(n_classes=3, models_per_class=2, test_per_class=1, views=8).save(p8)
    b = tmp_path / "b"
    s = train(_cfg(p8, b, f"train.init_from={a / 'last.pt'}", "train.lr=0", "train.max_steps=1"))
    assert s["step"] == 1
    wa, wb = load_checkpoint(a / "last.pt")["model"], load_checkpoint(b / "last.pt")["model"]
    old, new = wa[VIEWPOINT_PRIOR_WEIGHT], wb[VIEWPOINT_PRIOR_WEIGHT]
    assert old.shape[1] == 4 and new.shape == (old.shape[0], 8)
    for i in range(4):
        assert torch.equal(new[:, 2 * i], old[:, i])
        assert torch.allclose(new[:, 2 * i + 1], (old[:, i] + old[:, (i + 1) % 4]) / 2)
    convs = [k for k in wa if k.endswith("weight") and wa[k].dim() == 5]
    assert convs and all(torch.equal(wa[k], wb[k]) for k in convs)
    # vfe.evaluate scores the 8-view model's viewpoints on the 4-view data (view v is its view 2v);
    # the 4-view model on 8-view data has no exact bins: the metric is skipped with its reason
    from vfe.evaluate import evaluate

    fine = evaluate(b / "last.pt", data_path, precision="fp32")
    assert isinstance(fine["viewpoint_accuracy"], float) and 0.0 <= fine["viewpoint_accuracy"] <= 1.0
    coarse = evaluate(a / "last.pt", p8, precision="fp32")
    assert "not a multiple" in coarse["viewpoint_accuracy"]["skipped"]
    with pytest.raises(CheckpointError, match="multiple"):
        resample_viewpoints(wa, 4, 6)
    p6 = tmp_path / "v6.npz"
    make_synthetic_dataset(n_classes=3, models_per_class=2, test_per_class=1, views=6).save(p6)
    with pytest.raises(CheckpointError, match=r"init_from checkpoint .*last\.pt .*multiple"):
        train(_cfg(p6, tmp_path / "c", f"train.init_from={a / 'last.pt'}"))
    p4 = tmp_path / "c4.npz"  # 4 classes: a difference resampling does not cover
    make_synthetic_dataset(n_classes=4, models_per_class=2, test_per_class=1, views=8).save(p4)
    with pytest.raises(CheckpointError, match="n_classes"):
        train(_cfg(p4, tmp_path / "d", f"train.init_from={a / 'last.pt'}"))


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
    with pytest.raises(ValueError, match="unknown config key model.z_clas; valid keys in model: .*z_class"):
        load_config(TINY, ["model.z_clas=3"])
    with pytest.raises(ValueError, match="section.key=value"):
        load_config(TINY, ["train.epochs"])
    with pytest.raises(FileNotFoundError):
        load_config(tmp_path / "nope.yaml")
    with pytest.raises(ValueError, match="disagrees with the dataset"):
        train(_cfg(data_path, tmp_path / "x", "model.n_classes=5"))
    with pytest.raises(ValueError, match=r"train.augment_mirror must be a number in \[0, 1\], got 1.5"):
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


# -- an existing run folder -----------------------------------------------------------------------------
def _snapshot(out: Path) -> dict:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def test_existing_run_is_refused_and_kept(data_path, tmp_path, capsys):
    out = tmp_path / "run"
    train(_cfg(data_path, out))
    before = _snapshot(out)
    assert {"metrics.csv", "config.yaml", "last.pt", "best.pt"} <= set(before) and any(
        k.startswith("tb/") for k in before)
    with pytest.raises(RunExistsError, match=rf"{out}.*already holds a run.*--resume.*--overwrite"):
        train(_cfg(data_path, out, "train.max_steps=2"))
    with pytest.raises(ConfigError, match="train.epochs must be an integer >= 1, got -1"):
        train(_cfg(data_path, out, "train.epochs=-1"))
    capsys.readouterr()
    assert main(["--config", str(TINY), f"data.path={data_path}", f"train.out_dir={out}", "train.max_steps=2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("python -m vfe.train: error: train.out_dir") and "--overwrite" in err[0]
    assert _snapshot(out) == before  # nothing of the old run touched
    # resuming from a checkpoint of another folder into this one would mix two runs
    other = tmp_path / "other"
    train(_cfg(data_path, other, "train.max_steps=2"))
    with pytest.raises(RunExistsError, match="mix two runs"):
        train(_cfg(data_path, out, "train.epochs=2"), resume=other / "last.pt")
    with pytest.raises(ConfigError, match="exclude each other"):
        train(_cfg(data_path, out), resume=True, overwrite=True)
    with pytest.raises(SystemExit):
        main(["--config", str(TINY), f"train.out_dir={out}", "--resume", "--overwrite"])
    assert _snapshot(out) == before
    # --overwrite: the old run's files go first, the new run's are all that is left
    (out / "notes.txt").write_text("mine")
    s = train(_cfg(data_path, out, "train.max_steps=2"), overwrite=True)
    assert s["step"] == 2 and s["stopped"] == "max_steps"
    assert not (out / "best.pt").exists()  # the old run's best.pt removed, this run has no epoch done
    assert [int(r["step"]) for r in _train_rows(out)] == [1, 2]
    assert load_checkpoint(out / "last.pt")["step"] == 2
    assert not any(k in before for k in _snapshot(out) if k.startswith("tb/"))  # old event files gone
    assert (out / "notes.txt").read_text() == "mine"  # files that are not the run's are left alone


def test_empty_existing_folder_is_fine(data_path, tmp_path):
    out = tmp_path / "empty"
    out.mkdir()
    assert train(_cfg(data_path, out, "train.max_steps=1"))["step"] == 1


# -- non-finite values ----------------------------------------------------------------------------------
def _nan_loss_at(monkeypatch, call: int):
    """Make the `call`-th training loss (1-based) NaN through its reconstruction term."""
    import vfe.train as vt

    real, calls = vt.vfe_loss, [0]

    def loss(*args, **kwargs):
        terms = real(*args, **kwargs)
        calls[0] += 1
        if calls[0] == call:
            terms["rc"] = terms["rc"] * float("nan")
            terms["loss"] = terms["loss"] + terms["rc"]
        return terms

    monkeypatch.setattr(vt, "vfe_loss", loss)


def test_nan_loss_stops_and_keeps_last_finite_checkpoint(data_path, tmp_path, monkeypatch):
    out = tmp_path / "nan"
    _nan_loss_at(monkeypatch, 9)  # epoch 2 (6 steps per epoch), step 9
    with pytest.raises(NonFiniteError, match=r"non-finite rc, loss at step 9 .*last\.pt \(step 6\)") as info:
        train(_cfg(data_path, out, "train.epochs=2"))
    assert info.value.step == 9 and set(info.value.terms) == {"rc", "loss"}
    for name in ("last.pt", "best.pt"):  # the epoch-1 checkpoints, finite (load_checkpoint checks)
        ck = load_checkpoint(out / name)
        assert ck["step"] == 6 and ck["epoch"] == 1
    assert [int(r["step"]) for r in _train_rows(out)] == list(range(1, 9))


def test_nan_loss_cli_exit_code(data_path, tmp_path, monkeypatch, capsys):
    _nan_loss_at(monkeypatch, 1)
    out = tmp_path / "nan1"
    args = ["--config", str(TINY), f"data.path={data_path}", f"train.out_dir={out}", "train.bf16=false"]
    assert main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("python -m vfe.train: error: non-finite rc, loss at step 1") and "no checkpoint" in err
    assert not (out / "last.pt").exists()


def test_non_finite_weights_are_not_saved(data_path, tmp_path, monkeypatch):
    """Finite losses and gradients, but an optimizer step that leaves an inf weight at the epoch's last
    step: the checkpoint is refused, nothing with that weight is written."""

    class InfAdam(torch.optim.Adam):
        steps = 0

        def step(self, closure=None):
            out = super().step(closure)
            InfAdam.steps += 1
            if InfAdam.steps == 6:
                with torch.no_grad():
                    self.param_groups[0]["params"][0].view(-1)[0] = float("inf")
            return out

    monkeypatch.setattr(torch.optim, "Adam", InfAdam)
    out = tmp_path / "inf"
    with pytest.raises(NonFiniteError,
                       match=r"non-finite weights \(encoder\.convs\.0\.weight\) at step 6; not saved, no checkpoint"):
        train(_cfg(data_path, out))
    assert not (out / "last.pt").exists() and not (out / "best.pt").exists()


# -- config validation ----------------------------------------------------------------------------------
@pytest.mark.parametrize("override, message", [
    ("train.lr=abc", "train.lr must be a number >= 0, got 'abc'"),
    ("train.lr=.nan", "train.lr must be a finite number"),
    ("train.batch_size=0", "train.batch_size must be an integer >= 1, got 0"),
    ("train.epochs=-3", "train.epochs must be an integer >= 1, got -3"),
    ("train.epochs=1.7", "train.epochs must be an integer >= 1, got 1.7"),
    ("train.max_steps=0", "train.max_steps must be an integer >= 1 or null, got 0"),
    ("train.seed=-1", "train.seed must be an integer >= 0"),
    ("train.betas=[0.9]", "train.betas must be a list of 2"),
    ("train.betas=[0.9, 1.5]", r"train.betas\[1\] must be a number in \[0, 1\)"),
    ("train.bf16=maybe", "train.bf16 must be a boolean .* or 'auto'"),
    ("train.lr_schedule=step", "train.lr_schedule must be 'constant' or 'cosine'"),
    ("train.log_every=0", "train.log_every must be an integer >= 1"),
    ("data.val=train", "data.val must be 'val' or 'holdout' or 'val_shift' or 'test'"),
    ("data.val_fraction=1", r"data.val_fraction must be a number in \(0, 1\)"),
    ("data.val_batch_size=0", "data.val_batch_size must be an integer >= 1"),
    ("loss.rc_weight=abc", "loss.rc_weight must be a number, got 'abc'"),
    ("model.z_class=0", "VFEConfig.z_class must be a positive int"),
    ("train.lr.x=1", "train.lr is a value"),
    ("train=3", "train is a section"),
])
def test_bad_values_name_the_key(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(TINY, [override])


def test_numbers_in_overrides_and_files_and_nothing_written(data_path, tmp_path, capsys):
    cfg = load_config(TINY, ["train.lr=2e-3", "loss.rc_weight=5e-4", "train.max_steps=1e1", "train.epochs=2.0"])
    assert cfg["train"]["lr"] == 0.002 and cfg["loss"]["rc_weight"] == 0.0005
    assert cfg["train"]["max_steps"] == 10 and isinstance(cfg["train"]["max_steps"], int)
    assert cfg["train"]["epochs"] == 2 and isinstance(cfg["train"]["epochs"], int)
    path = tmp_path / "c.yaml"
    path.write_text("train:\n  lr: 2e-3\nloss:\n  kl_weight: 1E-3\n")
    cfg = load_config(path)
    assert cfg["train"]["lr"] == 0.002 and cfg["loss"]["kl_weight"] == 0.001
    path.write_text("train:\n  epochs: -3\n")
    with pytest.raises(ConfigError, match=rf"config file {path}: train.epochs must be an integer >= 1"):
        load_config(path)
    # the python API checks a hand-edited config before it writes anything
    out = tmp_path / "never"
    cfg = _cfg(data_path, out)
    cfg["train"]["batch_size"] = 0
    with pytest.raises(ConfigError, match="train.batch_size"):
        train(cfg)
    assert not out.exists()
    # the CLI: one argparse-style line, exit code 2, no traceback, no folder
    assert main(["--config", str(TINY), f"data.path={data_path}", f"train.out_dir={out}", "train.lr=abc"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["python -m vfe.train: error: override 'train.lr=abc': train.lr must be a number >= 0, got 'abc'"]
    assert not out.exists()


def test_translation_augmentation_moves_grids_by_the_drawn_label():
    """train.augment_translation: every sample gets a fresh l^t, and s° and s^f are the stored
    (untranslated) grids shifted by exactly that label's offset; the draw is seeded by the batch key."""
    import numpy as np

    from vfe.train import to_batch
    from vfe.voxel import translate, translation_offset

    ds = make_synthetic_dataset(n_classes=2, models_per_class=2, test_per_class=0, views=4, n_translations=9)
    ds.meta["translation_max"] = 1  # stored grids count as untranslated; labels 0..8 <-> (dx, dy) in [-1, 1]²
    idx = ds.indices("train")[:12]
    centre = 4
    x0, t0, _ = to_batch(ds, idx, False, translation=centre)   # label 4 = no shift
    assert np.array_equal(x0[:, 0].numpy(), ds.single_views(idx, np.full(len(idx), centre)))
    x, t, lab = to_batch(ds, idx, False, rng_key=[0, 3, 1, 0, 17], translate=True)
    labels = lab["translation"].numpy()
    assert len(np.unique(labels)) > 1 and labels.min() >= 0 and labels.max() < 9
    for n in range(len(idx)):
        dx, dy = (int(v) for v in translation_offset(labels[n], 1))
        a, b = x0[n, 0].numpy(), x[n, 0].numpy()
        # voxel (i, j, k) moved to (i + dx, j + dy, k), the vacated edge zero-filled
        assert np.array_equal(b[1 + dx:31 + dx, 1 + dy:31 + dy], a[1:31, 1:31]), (n, dx, dy)
        assert b.sum() <= a.sum()
        assert np.array_equal(t[n, 0].numpy(), translate(t0[n:n + 1, 0].numpy(), [labels[n]], 1)[0])
    again = to_batch(ds, idx, False, rng_key=[0, 3, 1, 0, 17], translate=True)[2]["translation"]
    assert np.array_equal(again.numpy(), labels)  # the same key (seed, epoch, batch, rank) on --resume
    other = to_batch(ds, idx, False, rng_key=[0, 4, 1, 0, 17], translate=True)[2]["translation"]
    assert not np.array_equal(other.numpy(), labels)  # a fresh draw in another epoch


def test_translation_augmentation_and_validation_split_in_a_run(data_path, tmp_path):
    # the synthetic file stores its translations baked in (translation_max 0): the switch is refused
    with pytest.raises(ConfigError, match="augment_translation"):
        train(_cfg(data_path, tmp_path / "t", "train.augment_translation=true", "train.max_steps=1"))
    # data.val=val holds out one of each class's two train models: 24 of 48 train samples, clean
    # views only (12) for validation
    s = train(_cfg(data_path, tmp_path / "v", "data.val=val", "train.epochs=1"))
    assert s["step"] == 3  # 24 samples, batch 8
    rows = [r for r in csv.DictReader(open(tmp_path / "v" / "metrics.csv")) if r["kind"] == "val"]
    assert rows and int(rows[-1]["val_samples"]) == 12


def test_device_key_validates_and_checkpoints_load_on_cpu(data_path, tmp_path, monkeypatch):
    """train.device: cpu | cuda | auto. cuda without a CUDA device is a clear error naming the key;
    auto falls back to the CPU. Checkpoints are written with CPU tensors and read with
    map_location="cpu", so one saved on a GPU loads on a CPU-only machine (the GPU side of that round
    trip needs a GPU and is not run here)."""
    import vfe.checkpoint as ck

    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="train.device=cuda, but torch .* sees no CUDA device"):
            train(_cfg(data_path, tmp_path / "cuda", "train.device=cuda", "train.max_steps=1"))
        assert not (tmp_path / "cuda").exists()
        s = train(_cfg(data_path, tmp_path / "auto", "train.device=auto", "train.max_steps=1"))
        assert s["step"] == 1
    with pytest.raises(ConfigError, match="train.device must be 'cpu' or 'cuda' or 'auto'"):
        load_config(TINY, ["train.device=gpu"])
    # to_cpu: nested state, tensors moved (CPU tensors kept as they are), other values untouched
    t = torch.ones(2)
    state = {"model": {"w": t}, "optimizer": {"state": {0: {"exp_avg": t}}, "param_groups": [{"lr": 0.1}]},
             "rng": {"torch": [torch.zeros(3, dtype=torch.uint8)]}, "epoch": 3}
    out = ck.to_cpu(state)
    assert out["model"]["w"] is t and out["optimizer"]["param_groups"][0]["lr"] == 0.1 and out["epoch"] == 3
    seen = {}
    real_load = torch.load

    def spy(*args, **kwargs):
        seen.update(kwargs)
        return real_load(*args, **kwargs)

    monkeypatch.setattr(torch, "load", spy)
    ck.save_checkpoint(tmp_path / "c.pt", {"model": {"w": t}, "model_config": {}})
    ck.load_checkpoint(tmp_path / "c.pt")
    assert seen.get("map_location") == "cpu" and seen.get("weights_only") is True


def test_epoch_order_class_balance():
    """alpha 0 is the plain permutation; alpha 1 gives every class an equal share (±1) of the epoch,
    each class's samples repeated as evenly as possible; the order is a function of the rng key."""
    import numpy as np

    from vfe.train import epoch_order

    classes = np.repeat(np.arange(3), [60, 30, 10])
    idx = np.arange(100)[::-1].copy()
    assert np.array_equal(epoch_order(idx, classes, 0.0, np.random.default_rng([4, 2])),
                          np.random.default_rng([4, 2]).permutation(idx))
    order = epoch_order(idx, classes, 1.0, np.random.default_rng([4, 2]))
    assert len(order) == 100
    per_class = np.bincount(classes[order], minlength=3)
    assert per_class.max() - per_class.min() <= 1 and per_class.sum() == 100
    reps = np.bincount(order, minlength=100)
    for c in range(3):  # within a class, counts differ by at most one (tiled permutations)
        r = reps[classes == c]
        assert r.max() - r.min() <= 1 and r.min() >= (1 if c else 0)
    half = np.bincount(classes[epoch_order(idx, classes, 0.5, np.random.default_rng(0))], minlength=3)
    expect = 100 * np.sqrt([60, 30, 10]) / np.sqrt([60, 30, 10]).sum()
    assert np.abs(half - expect).max() < 1.0
    assert np.array_equal(order, epoch_order(idx, classes, 1.0, np.random.default_rng([4, 2])))


def test_class_balanced_run_resumes_exactly(data_path, tmp_path):
    """train.class_balance in a run: a resumed run is step for step the uninterrupted one, and the
    option changes the order (so the losses) against the plain permutation."""
    extra = ("train.epochs=2", "train.class_balance=1.0")
    full, part, plain = tmp_path / "full", tmp_path / "part", tmp_path / "plain"
    train(_cfg(data_path, full, *extra))
    train(_cfg(data_path, part, *extra, "train.max_steps=4"))
    with pytest.raises(CheckpointError, match="train.class_balance: 1.0 there, 0.0 here"):
        train(_cfg(data_path, part, "train.epochs=2"), resume=True)  # another order: refused, not skewed
    train(_cfg(data_path, part, *extra), resume=True)
    _assert_same_run(full, part)
    train(_cfg(data_path, plain, "train.epochs=2"))
    assert any(float(x["loss"]) != float(y["loss"]) for x, y in zip(_train_rows(full), _train_rows(plain)))


def test_resume_on_other_data_is_refused(data_path, tmp_path):
    """A checkpoint records which samples it trained on (vfe.train.split_fingerprint): --resume on a
    dataset with the same shape but other models at the same indices (a rebuild from another source)
    is refused, naming the file; the same data rebuilt identically resumes."""
    import numpy as np

    from vfe.dataset import VoxelDataset
    from vfe.train import split_fingerprint, split_indices

    part = tmp_path / "part"
    train(_cfg(data_path, part, "train.epochs=2", "train.max_steps=4"))
    state = load_checkpoint(part / "last.pt")
    ds = VoxelDataset.load(data_path)
    cfg = _cfg(data_path, part)
    tr, va = split_indices(ds, cfg["data"], int(cfg["train"]["seed"]))
    assert state["split_fingerprint"] == split_fingerprint(ds, tr, va)
    same = tmp_path / "same.npz"
    ds.save(same)  # an identical rebuild: accepted
    other = tmp_path / "other.npz"
    ds.meta = {**ds.meta, "models": list(reversed(ds.meta["models"]))}  # other models at the same indices
    ds.label_viewpoint = np.roll(ds.label_viewpoint, 1)
    ds.save(other)
    with pytest.raises(CheckpointError, match=r"other samples than .*other\.npz.*split fingerprint"):
        train(_cfg(other, part, "train.epochs=2"), resume=True)
    s = train(_cfg(same, part, "train.epochs=2"), resume=True)
    assert s["step"] == 12


def test_stretch_augmentation_stretches_view_and_shape_alike(data_path, tmp_path):
    """train.augment_stretch: s° and s^f of a sample stretched by the same factors before the
    translation, drawn from the batch's seeded generator (the same batch twice: the same grids)."""
    import numpy as np

    from vfe.dataset import VoxelDataset
    from vfe.protocol import centre_translation
    from vfe.train import to_batch
    from vfe.voxel import stretch_factors, stretch_grids, translate

    ds = VoxelDataset.load(data_path)
    idx = np.arange(8)
    x1, t1, l1 = to_batch(ds, idx, False, rng_key=[0, 1, 2], translate=True, stretch=1.3)
    x2, t2, _ = to_batch(ds, idx, False, rng_key=[0, 1, 2], translate=True, stretch=1.3)
    assert torch.equal(x1, x2) and torch.equal(t1, t2)
    x0, t0, l0 = to_batch(ds, idx, False, rng_key=[0, 1, 2], translate=True)
    assert torch.equal(l0["translation"], l1["translation"]) and not torch.equal(x0, x1)
    # by hand: the same generator draws the translation, then the factors
    rng = np.random.default_rng([0, 1, 2])
    tl = rng.integers(0, ds.n_translations, len(idx))
    c = np.full(len(idx), centre_translation(ds))
    views, full = ds.single_views(idx, c), ds.full_shapes(idx, c)
    f = stretch_factors(views, rng, 1.3)
    k = ds.translation_max

    def shift(grids):
        return translate(grids, tl, k) if k else grids

    assert (f != 1).any()
    assert np.array_equal(x1[:, 0].numpy() > 0.5, shift(stretch_grids(views, f)))
    assert np.array_equal(t1[:, 0].numpy(), shift(stretch_grids(full, f)))
    s = train(_cfg(data_path, tmp_path / "run", "train.augment_stretch=1.2"))
    assert s["step"] == 6


def test_cutout_augmentation_hides_a_patch_of_the_view_only(data_path, tmp_path):
    """train.augment_cutout: each training view s° loses voxels inside one (y, z) patch through every
    depth, drawn from the batch's seeded generator after the translation and mirror; s^f, the labels
    and the rest of the view are those of the batch without it."""
    import numpy as np

    from vfe.dataset import VoxelDataset
    from vfe.train import to_batch

    ds = VoxelDataset.load(data_path)
    idx = np.arange(8)
    x0, t0, l0 = to_batch(ds, idx, False, rng_key=[0, 1, 2], translate=True)
    x1, t1, l1 = to_batch(ds, idx, False, rng_key=[0, 1, 2], translate=True, cutout=0.6)
    x2, _, _ = to_batch(ds, idx, False, rng_key=[0, 1, 2], translate=True, cutout=0.6)
    assert torch.equal(x1, x2) and torch.equal(t0, t1)
    assert all(torch.equal(l0[k], l1[k]) for k in l0)
    v0, v1 = x0[:, 0].numpy() > 0.5, x1[:, 0].numpy() > 0.5
    assert not (v1 & ~v0).any() and (v0 & ~v1).any()  # only removed, and something is
    for a, b in zip(v0, v1):
        assert b.any()
        gone = np.argwhere(a & ~b)
        if not len(gone):
            continue
        y0, z0 = gone[:, 1:].min(0)
        y1, z1 = gone[:, 1:].max(0)
        assert not b[:, y0:y1 + 1, z0:z1 + 1].any()  # the patch is empty at every depth
    s = train(_cfg(data_path, tmp_path / "run", "train.augment_cutout=0.5"))
    assert s["step"] == 6
    with pytest.raises(ValueError, match="augment_cutout"):
        _cfg(data_path, tmp_path / "bad", "train.augment_cutout=1.0")


def test_stretch_reads_the_files_pad_and_refuses_other_frames(data_path):
    """VoxelDataset.stretched anchors at the pad the file was built with (its build_config) and refuses a
    frame whose largest extent does not fill the grid (canonical, footprint)."""
    import numpy as np

    from vfe.dataset import VoxelDataset

    ds = VoxelDataset.load(data_path)
    ds.meta["build_config"] = {**(ds.meta.get("build_config") or {}), "pad": 5}
    assert ds.pad == 5
    ds.meta["frame_scale"] = "footprint:1.414"
    with pytest.raises(ValueError, match="'extent' frame.*footprint:1.414"):
        ds.stretched(np.arange(2), np.random.default_rng(0), 1.2)


def test_weight_average_is_saved_validated_and_resumes_exactly(data_path, tmp_path):
    """train.ema: the trained weights ('train_model') are those of a run without it; 'model' (what
    evaluation, bundling and init_from read) is their average, validated; a resumed run continues both
    exactly; a resume with another decay is refused."""
    extra = ("train.epochs=2", "train.ema=0.5")
    full, part, plain = tmp_path / "full", tmp_path / "part", tmp_path / "plain"
    train(_cfg(data_path, plain, "train.epochs=2"))
    train(_cfg(data_path, full, *extra))
    st, ref = load_checkpoint(full / "last.pt"), load_checkpoint(plain / "last.pt")["model"]
    assert st["ema_steps"] == st["step"] == 12
    assert all(torch.allclose(st["train_model"][k].float(), ref[k].float(), atol=1e-5) for k in ref)
    assert any(not torch.allclose(st["model"][k].float(), ref[k].float(), atol=1e-4)
               for k in ref if ref[k].is_floating_point())
    vae, _ = load_model(full / "last.pt")  # the average loads as the model
    assert torch.equal(vae.state_dict()["encoder.convs.0.weight"], st["model"]["encoder.convs.0.weight"])
    train(_cfg(data_path, part, *extra, "train.max_steps=4"))
    with pytest.raises(CheckpointError, match="train.ema: 0.5 there, 0.0 here"):
        train(_cfg(data_path, part, "train.epochs=2"), resume=True)
    train(_cfg(data_path, part, *extra), resume=True)
    _assert_same_run(full, part)
    a, b = load_checkpoint(full / "last.pt")["train_model"], load_checkpoint(part / "last.pt")["train_model"]
    assert all(torch.allclose(a[k].float(), b[k].float(), atol=1e-5) for k in a)


def test_weight_average_has_batch_norm_statistics_of_its_own_weights(data_path, tmp_path):
    """train.ema saves its average with BatchNorm statistics recomputed for the averaged weights (not an
    average of the statistics, which turned session 29's VAE average into a one-class model early in its
    run); scripts/refresh_ema_bn.py (vfe.train.refresh_checkpoint_batch_norm) gives an older checkpoint's
    average the same statistics."""
    from vfe.train import refresh_checkpoint_batch_norm

    run = tmp_path / "ema"
    train(_cfg(data_path, run, "train.epochs=1", "train.ema=0.5"))
    st = load_checkpoint(run / "last.pt")
    stats = [k for k in st["model"] if k.endswith(("running_mean", "running_var"))]
    assert stats
    old = {k: v for k, v in st.items() if k not in ("format", "model_sha256")}
    old["model"] = {k: v * 3 + 1 if k in stats else v for k, v in st["model"].items()}  # statistics not its own
    save_checkpoint(tmp_path / "old.pt", old)
    new = load_checkpoint(refresh_checkpoint_batch_norm(tmp_path / "old.pt", tmp_path / "new.pt"))["model"]
    for k in stats:
        assert torch.allclose(new[k], st["model"][k], atol=1e-5), k
    assert all(torch.equal(new[k], st["model"][k]) for k in st["model"] if k not in stats and "num_batches" not in k)
    plain = tmp_path / "plain"
    train(_cfg(data_path, plain, "train.max_steps=2"))
    with pytest.raises(CheckpointError, match="not a train.ema run"):
        refresh_checkpoint_batch_norm(plain / "last.pt", tmp_path / "x.pt")
    with pytest.raises(ValueError, match="is the source checkpoint"):
        refresh_checkpoint_batch_norm(tmp_path / "old.pt", tmp_path / "old.pt")


def test_trained_weights_copy_scores_the_run_without_its_average(data_path, tmp_path):
    """scripts/trained_weights.py (vfe.checkpoint.trained_weights_checkpoint): the copy's model is the
    run's trained weights, it loads and evaluates like any checkpoint, cannot resume, and a checkpoint
    without an average is refused with a message naming it."""
    from vfe.checkpoint import trained_weights_checkpoint

    run = tmp_path / "ema"
    train(_cfg(data_path, run, "train.epochs=1", "train.ema=0.5"))
    out = trained_weights_checkpoint(run / "last.pt", tmp_path / "trained.pt")
    st, copy = load_checkpoint(run / "last.pt"), load_checkpoint(out)
    assert all(torch.equal(copy["model"][k], st["train_model"][k]) for k in st["train_model"])
    weights = [k for k in st["model"] if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert not all(torch.equal(copy["model"][k], st["model"][k]) for k in weights)  # not the average's
    assert "optimizer" not in copy and "train_model" not in copy and "train_model of" in copy["weights_source"]
    vae, _ = load_model(out)
    assert torch.equal(vae.state_dict()["encoder.convs.0.weight"], st["train_model"]["encoder.convs.0.weight"])
    with pytest.raises(CheckpointError, match="no trained weights"):
        train(_cfg(data_path, tmp_path / "resumed", "train.epochs=1", "train.ema=0.5"), resume=str(out))
    plain = tmp_path / "plain"
    train(_cfg(data_path, plain, "train.max_steps=2"))
    r = subprocess.run([sys.executable, "scripts/trained_weights.py", str(plain / "last.pt"), str(tmp_path / "x.pt")],
                       capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 2 and "plain/last.pt has no trained weights" in r.stderr
    assert not (tmp_path / "x.pt").exists()

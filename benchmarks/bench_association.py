#!/usr/bin/env python
"""Benchmark of semantic data association: semantic EM vs geometry-only EM vs NN vs Hungarian.

Every method runs on the same seeded sequences (:func:`vfe.slam.simulate.simulate_sequence`),
sweeping the detection position noise σ (at clutter rate 1) and the clutter rate (at σ = 0.2 m).
All mappers share one :class:`vfe.slam.EMConfig` built from the simulator's true noise models
(odometry σ, sensor range/FOV, clutter density = rate / sensed area), except for one switch set
per method to its better value (``METHOD_OVERRIDES``: no drift inflation for the hard baselines).

Metrics (per sequence, then mean and 95 % t-interval over seeds):

* landmark↔object matching: count N[l, o] = real detections of object o hard-assigned to final
  landmark l over the episode; a one-to-one matching maximising Σ N (Hungarian, pairs with N > 0);
* ``assoc_acc``: fraction of all detections associated correctly — a detection of object o is
  correct iff it went to o's matched landmark; a clutter detection iff it went to no matched
  landmark (clutter, or a tentative landmark that was pruned / matches no object);
  ``assoc_acc_obj``: the same over object detections only;
* the next metrics use the *confirmed* final landmarks (``mapper.confirmed_landmarks``: at least
  ``confirm_min_obs`` effective observations; tentative ones may still be pruned);
* ``count_err``: |#confirmed landmarks − #objects detected ≥ 3 times|;
* ``duplicates``: Σ_o (#confirmed landmarks whose majority object is o) − 1, over o with ≥ 1;
* ``merges``: #confirmed landmarks that took ≥ 2 detections from each of ≥ 2 objects, each
  ≥ 20 % of the landmark's object detections;
* ``class_acc``: matched confirmed landmarks whose label equals the object's class;
* ``mota``, ``idf1`` (motmetrics): frame t's ground truth = objects detected in t at their true
  positions, hypotheses = confirmed landmarks the frame's detections were assigned to, at their
  estimates after step t; match radius 1 m;
* ``ate``: RMSE of the estimated positions of all poses; ``ms_step``: mean wall time of a step.

Also: exact-vs-k-best marginal error on random frames, the per-step cost at 10 landmarks in
view and 5 detections a frame (every mapper, and the semantic EM on its reference path
``REFERENCE_PATH``: scipy M-step, no empty-frame skip, frame-by-frame E-step), and the per-step
cost and problem sizes (variables per M-step solve, frames associated) in the first vs the last
100 steps of a long episode (500 steps; 250 with ``--quick``).

``--features synthetic`` (default) uses the synthetic provider; ``--features encoder --data FILE``
samples each detection's μ^{sC} from a random test single view of the true class, encoded by
``vfe.api.load_encoder()`` (not available yet: a clear error says so).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # tiny dense algebra: threads only add contention

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy import stats  # noqa: E402
from scipy.optimize import linear_sum_assignment  # noqa: E402

from vfe.fileio import atomic_write_text  # noqa: E402
from vfe.slam import (  # noqa: E402
    Detection,
    EMConfig,
    GeometricEMMapper,
    HungarianMapper,
    NearestNeighbourMapper,
    SemanticEMMapper,
    SimConfig,
    association_weights,
    frame_log_likelihoods,
    simulate_sequence,
)

METHODS = {
    "semantic_em": SemanticEMMapper,
    "geometric_em": GeometricEMMapper,
    "hungarian": HungarianMapper,
    "nearest_neighbour": NearestNeighbourMapper,
}
# Per-method settings. Inflating the landmark covariance by the odometry drift since it was last
# seen (EMConfig.drift_inflation) helps the soft, jointly-normalised EM association but widens the
# gate of the hard one-shot baselines, whose wrong decisions then corrupt the map (measured, 5 seeds,
# 120 steps: Hungarian assoc_acc 0.909 -> 0.849 at σ=0.1, NN 0.879 -> 0.811; geometric EM
# unchanged 0.909 -> 0.915, semantic EM 0.931 -> 0.969). Each method runs with its better setting.
METHOD_OVERRIDES = {
    "hungarian": {"drift_inflation": False},
    "nearest_neighbour": {"drift_inflation": False},
}
METRICS = ["assoc_acc", "assoc_acc_obj", "clutter_rej", "count_err", "duplicates", "merges",
           "class_acc", "mota", "idf1", "ate", "ms_step"]


# ---------------------------------------------------------------------------------------------
# features
# ---------------------------------------------------------------------------------------------
def encoder_feature_provider(data_path: str):
    """--features encoder: μ^{sC} of a random *test* single view of the true class, encoded by the
    trained encoder, and its class log-likelihoods log p_ψ(μ | c). Returns (provider, n_classes)."""
    if data_path is None:
        raise SystemExit("--features encoder needs --data FILE (a VoxelDataset .npz)")
    try:
        from vfe.api import load_encoder  # lazy: the encoder module lands in another issue
    except ImportError as err:
        raise SystemExit(f"--features encoder needs vfe.api.load_encoder(), which is not available "
                         f"({err}); use --features synthetic until the encoder module exists") from err
    from vfe.dataset import VoxelDataset

    encoder = load_encoder()
    ds = VoxelDataset.load(data_path)
    test = ds.indices("test")
    cls = ds.labels(test)["class"]
    by_class = {int(c): test[cls == c] for c in np.unique(cls)}
    n_classes = len(ds.classes)

    def provider(class_ids, rng):
        idx = np.array([rng.choice(by_class[int(c)]) if int(c) in by_class
                        else rng.choice(test) for c in class_ids])
        views = ds.single_views(idx)
        enc = encoder.encode(views)  # q_φ(z | s°) of the single views
        mu = np.asarray(enc.mu_C, dtype=float)  # μ^{sC} = (μ^{sc}, μ^{si}), the landmark feature
        ll = np.asarray(encoder.class_log_likelihood(enc), dtype=float)  # log N(μ^{sc}; μ^c_ψ, I)
        return mu, ll

    return provider, n_classes


# ---------------------------------------------------------------------------------------------
# running and scoring
# ---------------------------------------------------------------------------------------------
def mapper_config(sim: SimConfig, n_objects: int = 14) -> EMConfig:
    area = 0.5 * sim.sensor_range**2 * sim.sensor_fov
    clutter_density = max(sim.clutter_rate, 0.1) / area
    # new objects per frame per m² of the sensed area, roughly: every object enters view once
    birth_density = max(n_objects / (sim.steps * area), 1e-3)
    return EMConfig(odometry_sigma=tuple(sim.odometry_sigma),
                    clutter_density=clutter_density,
                    birth_density=birth_density,
                    sensor_range=sim.sensor_range, sensor_fov=sim.sensor_fov)


def run_method(name, seq, cfg: EMConfig):
    m = METHODS[name](dataclasses.replace(cfg, **METHOD_OVERRIDES.get(name, {})))
    m.reset(seq.poses[0])
    log = []
    t0 = time.perf_counter()
    for u, dets, ids in zip(seq.odometry, seq.detections, seq.true_ids):
        m.step(u, dets)
        pos = m.landmark_positions(confirmed_only=True)
        log.append((ids, np.array(m.last_assignment, dtype=np.int64), pos))
    dt = time.perf_counter() - t0
    return m, log, 1e3 * dt / len(seq.odometry)


def score(seq, mapper, log, ms_step) -> dict:
    import motmetrics as mm

    final = {lm.id: lm for lm in mapper.landmarks}
    confirmed = {lm.id for lm in mapper.confirmed_landmarks}
    lids = sorted(final)
    n_obj = len(seq.object_positions)
    counts = np.zeros((len(lids), n_obj))
    lrow = {lid: i for i, lid in enumerate(lids)}
    det_per_obj = np.zeros(n_obj)
    for ids, assign, _ in log:
        for o, a in zip(ids, assign):
            if o >= 0:
                det_per_obj[o] += 1
                if a in lrow:
                    counts[lrow[a], o] += 1
    match_of_obj = {}
    if len(lids):
        r, c = linear_sum_assignment(-counts)
        for i, o in zip(r, c):
            if counts[i, o] > 0:
                match_of_obj[int(o)] = lids[i]
    matched = set(match_of_obj.values())
    ok_obj = ok_cl = n_o = n_c = 0
    for ids, assign, _ in log:
        for o, a in zip(ids, assign):
            if o >= 0:
                n_o += 1
                ok_obj += int(match_of_obj.get(int(o), -99) == a)
            else:
                n_c += 1
                ok_cl += int(a not in matched)
    conf_rows = [i for i, lid in enumerate(lids) if lid in confirmed]
    majority = [int(np.argmax(counts[i])) for i in conf_rows if counts[i].sum() > 0]
    dup = sum(max(majority.count(o) - 1, 0) for o in set(majority))
    merges = 0
    for i in conf_rows:
        tot = counts[i].sum()
        if tot > 0 and np.sum((counts[i] >= 2) & (counts[i] >= 0.2 * tot)) >= 2:
            merges += 1
    observed = int(np.sum(det_per_obj >= 3))
    cls_ok = [final[lid].label == seq.object_classes[o] for o, lid in match_of_obj.items()
              if lid in confirmed]
    acc = mm.MOTAccumulator(auto_id=True)
    for ids, assign, pos in log:
        gt = [int(o) for o in ids if o >= 0]
        gt_u = sorted(set(gt))
        hyp = sorted({int(a) for a in assign if a >= 0 and int(a) in pos})
        gpts = seq.object_positions[gt_u].reshape(-1, 2)
        hpts = np.array([pos[h] for h in hyp]).reshape(-1, 2)
        acc.update(gt_u, hyp, mm.distances.norm2squared_matrix(gpts, hpts, max_d2=1.0))
    summ = mm.metrics.create().compute(acc, metrics=["mota", "idf1"], name="x")
    est = mapper.poses
    ate = float(np.sqrt(np.mean(np.sum((est[:, :2] - seq.poses[:, :2]) ** 2, axis=1))))
    return {
        "assoc_acc": (ok_obj + ok_cl) / max(n_o + n_c, 1),
        "assoc_acc_obj": ok_obj / max(n_o, 1),
        "clutter_rej": ok_cl / n_c if n_c else float("nan"),
        "count_err": abs(len(confirmed) - observed),
        "duplicates": dup,
        "merges": merges,
        "class_acc": float(np.mean(cls_ok)) if cls_ok else float("nan"),
        "mota": float(summ["mota"].iloc[0]),
        "idf1": float(summ["idf1"].iloc[0]),
        "ate": ate,
        "ms_step": ms_step,
    }


def ci95(values):
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=float)
    if len(v) == 0:
        return float("nan"), float("nan")
    if len(v) == 1 or np.all(v == v[0]):
        return float(v.mean()), 0.0
    half = stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v))
    return float(v.mean()), float(half)


def sweep(settings, seeds, steps, provider_factory, n_classes):
    results = []
    for sigma, clutter in settings:
        sim = SimConfig(position_sigma=sigma, clutter_rate=clutter, steps=steps,
                        n_classes=n_classes)
        per = {m: [] for m in METHODS}
        for seed in seeds:
            seq = simulate_sequence(seed, sim, provider_factory())
            cfg = mapper_config(sim, len(seq.object_positions))
            for name in METHODS:
                mapper, log, ms = run_method(name, seq, cfg)
                per[name].append(score(seq, mapper, log, ms))
        for name in METHODS:
            row = {"position_sigma": sigma, "clutter_rate": clutter, "method": name,
                   "seeds": len(seeds)}
            for k in METRICS:
                mean, half = ci95([r[k] for r in per[name]])
                row[k] = mean
                row[k + "_ci95"] = half
            if name != "semantic_em":
                # paired over the shared seeds: semantic EM − this method (t-interval, t-test)
                d = [a["assoc_acc"] - b["assoc_acc"] for a, b in zip(per["semantic_em"], per[name])]
                mean, half = ci95(d)
                row["semantic_minus_assoc_acc"] = mean
                row["semantic_minus_assoc_acc_ci95"] = half
                row["semantic_minus_assoc_acc_p"] = (
                    float(stats.ttest_1samp(d, 0.0).pvalue) if len(d) > 1 and np.std(d) > 0 else float("nan"))
            results.append(row)
        print(f"  done σ={sigma} clutter={clutter}", file=sys.stderr)
    return results


# ---------------------------------------------------------------------------------------------
# E-step accuracy and cost
# ---------------------------------------------------------------------------------------------
def random_frame(rng, n_lm, n_det, sigma=0.2, n_classes=5, dim=8):
    means = rng.standard_normal((n_classes, dim))
    lm = rng.uniform(0, 2.0, (n_lm, 2))
    cls = rng.integers(0, n_classes, n_lm)
    pick = rng.choice(n_lm, min(n_det, n_lm), replace=False)
    z = lm[pick] + sigma * rng.standard_normal((len(pick), 2))
    mu = means[cls[pick]] + rng.standard_normal((len(pick), dim))
    ll = -0.5 * ((mu[:, None] - means[None]) ** 2).sum(-1)
    lb = np.log(np.full((n_lm, n_classes), 0.02))
    lb[np.arange(n_lm), cls] = np.log(0.92)
    cov = np.tile(sigma**2 * np.eye(2), (len(pick), 1, 1))
    lcov = np.tile(0.05**2 * np.eye(2), (n_lm, 1, 1))
    return frame_log_likelihoods(np.zeros(3), z, cov, lm, lcov, det_class_loglik=ll,
                                 lm_class_logbelief=lb, birth_density=0.05, clutter_density=0.05)


def kbest_error(n_frames, rng):
    out = {}
    ks = [1, 3, 10, 30, 100]
    errs = {k: [] for k in ks}
    for _ in range(n_frames):
        ll, lb, lc = random_frame(rng, 6, 5)
        ex = association_weights(ll, lb, lc, method="exact", exact_max_size=99).weights
        for k in ks:
            kb = association_weights(ll, lb, lc, method="kbest", k_best=k).weights
            errs[k].append(np.abs(kb - ex).max())
    for k in ks:
        out[f"k={k}"] = {"max_abs_err": float(np.max(errs[k])),
                         "mean_max_abs_err": float(np.mean(errs[k]))}
    return out


def estep_cost(rng, reps=20):
    """E-step time at 10 landmarks × 5 detections: exact permanent (size 15) vs k-best."""
    ll, lb, lc = random_frame(rng, 10, 5)
    ll = np.where(np.isfinite(ll), ll, -30.0)  # no gating: one component of size 15 (worst case)
    out = {}
    for label, kw in [("exact_n15", dict(method="exact", exact_max_size=99)),
                      ("kbest_k50", dict(method="kbest", k_best=50))]:
        association_weights(ll, lb, lc, **kw)
        t0 = time.perf_counter()
        for _ in range(reps):
            association_weights(ll, lb, lc, **kw)
        out[label + "_ms"] = 1e3 * (time.perf_counter() - t0) / reps
    return out


def _timing_summary(m, skip=0) -> dict:
    t = m.timings[skip:]
    def mean(k):
        return float(np.mean([x[k] for x in t]))
    return {"ms_step": mean("total_ms"), "e_step_ms": mean("e_step_ms"),
            "m_step_ms": mean("m_step_ms"), "solve_variables_mean": mean("solve_variables"),
            "solve_variables_max": int(max(x["solve_variables"] for x in t)),
            "solve_iterations_mean": mean("solve_iterations"),
            "associated_frames_mean": mean("associated_frames")}


# the mapper without its fast paths (scipy least_squares M-step, full EM on empty frames,
# frame-by-frame E-step, every window frame re-associated): the reference the speed-ups are
# measured against, in the same run
REFERENCE_PATH = {"solver": "scipy", "skip_empty_frames": False, "batch_estep": False,
                  "reassociate_tol": None}


def step_cost_10x5(steps=60, seed=0, repeats=5):
    """Per-step cost of every mapper with 10 landmarks in view and 5 detections a frame (+ the
    semantic EM on its reference path, same frames: the ratio is the speed-up). The semantic-EM
    pass interleaved with env renders is then repeated ``repeats`` more times (fresh mapper, same
    frames and rooms): the ratio of each repeat, and the median over the first pass and the
    repeats, so one burst of load does not decide it."""
    rng = np.random.default_rng(seed)
    objs = np.stack([rng.uniform(1.0, 3.5, 10), rng.uniform(-1.5, 1.5, 10)], 1)
    means = rng.standard_normal((5, 8))
    cls = rng.integers(0, 5, 10)
    frames = []
    for _ in range(steps):
        pick = rng.choice(10, 5, replace=False)
        z = objs[pick] + 0.15 * rng.standard_normal((5, 2))
        mu = means[cls[pick]] + rng.standard_normal((5, 8))
        ll = -0.5 * ((mu[:, None] - means[None]) ** 2).sum(-1) - 4 * np.log(2 * np.pi)
        frames.append([Detection(z[i], 0.0225 * np.eye(2), ll[i], mu[i]) for i in range(5)])
    cfg = EMConfig(odometry_sigma=(0.01, 0.01, 0.005), sensor_range=4.0,
                   sensor_fov=np.deg2rad(120), clutter_density=0.05, birth_density=0.1)
    out = {}
    runs = [(name, cls_, cfg) for name, cls_ in METHODS.items()]
    runs.append(("semantic_em_reference_path", SemanticEMMapper,
                 dataclasses.replace(cfg, **REFERENCE_PATH)))
    # the schedule before incremental EM: two EM iterations per step, the first on the new frame
    runs.append(("semantic_em_two_iterations", SemanticEMMapper,
                 dataclasses.replace(cfg, em_iterations=2, incremental_em=False)))
    render = RenderClock()
    for name, cls_, c in runs:
        m = cls_(c)
        m.reset()
        for f in frames:
            m.step(np.zeros(3), f)
            if name == "semantic_em":
                render.tick()  # interleaved: load on a shared machine hits both alike
        out[name] = {**_timing_summary(m, 10), "landmarks": len(m.landmarks)}
    out["semantic_em_speedup_vs_reference"] = (out["semantic_em_reference_path"]["ms_step"]
                                               / out["semantic_em"]["ms_step"])
    out["semantic_em_speedup_vs_two_iterations"] = (out["semantic_em_two_iterations"]["ms_step"]
                                                    / out["semantic_em"]["ms_step"])
    if render.times:
        out["env_render_ms"] = render.mean_ms(skip=10)
        out["semantic_em_over_env_render"] = out["semantic_em"]["ms_step"] / out["env_render_ms"]
        ratios = []
        for _ in range(repeats):
            m, rc = METHODS["semantic_em"](cfg), RenderClock()  # the same rooms as the first pass
            m.reset()
            for f in frames:
                m.step(np.zeros(3), f)
                rc.tick()
            ratios.append(_timing_summary(m, 10)["ms_step"] / rc.mean_ms(skip=10))
            rc.close()
        out["semantic_em_over_env_render_repeats"] = ratios
        out["semantic_em_over_env_render_median"] = float(np.median(ratios + [out["semantic_em_over_env_render"]]))
    render.close()
    return out


class RenderClock:
    """Steps a ``VFEObjectSearch-v0`` (default camera and room) and keeps its render times, so that
    the mapper's per-step cost is read as a ratio to the render of the same run, interleaved step
    by step with it. Without the env (import error) it records nothing."""

    def __init__(self, seed: int = 0):
        self.times: list[float] = []
        self.env = None
        try:
            import gymnasium as gym

            import vfe_env
        except ImportError as err:
            print(f"  env render time skipped: {err}", file=sys.stderr)
            return
        self.env = gym.make(vfe_env.ENV_ID, features="geometry")
        self.rng = np.random.default_rng(seed)
        self.env.reset(seed=seed)

    def tick(self) -> None:
        if self.env is None:
            return
        _, _, term, trunc, _ = self.env.step(int(self.rng.choice([1, 1, 1, 2, 3])))
        self.times.append(self.env.unwrapped.timings.get("render", 0.0))
        if term or trunc:
            self.env.reset(seed=int(self.rng.integers(1 << 30)))

    def mean_ms(self, skip: int = 0) -> float:
        return 1e3 * float(np.mean(self.times[skip:]))

    def close(self) -> None:
        if self.env is not None:
            self.env.close()


def flatness(steps, seed=0, window=100):
    """Semantic EM on a long episode: per-step time and problem sizes (variables per M-step
    solve, frames associated per step) in the first vs the last ``window`` steps."""
    sim = SimConfig(steps=steps, loops=steps / 100.0, clutter_rate=1.0, position_sigma=0.2)
    seq = simulate_sequence(seed, sim)
    m, _, _ = run_method("semantic_em", seq, mapper_config(sim))
    t = m.timings

    def part(ts):
        return {"ms_step": float(np.mean([x["total_ms"] for x in ts])),
                "solve_variables_mean": float(np.mean([x["solve_variables"] for x in ts
                                                       if x["solves"]] or [0])),
                "solve_variables_max": int(max(x["solve_variables"] for x in ts)),
                "associated_frames_mean": float(np.mean([x["associated_frames"] for x in ts]))}

    first, last = part(t[:window]), part(t[-window:])
    return {"steps": steps, f"first_{window}": first, f"last_{window}": last,
            "last_over_first_ms": last["ms_step"] / first["ms_step"],
            "landmarks_end": len(m.landmarks)}


# ---------------------------------------------------------------------------------------------
# output
# ---------------------------------------------------------------------------------------------
def markdown(results) -> str:
    cols = ["assoc_acc", "assoc_acc_obj", "clutter_rej", "count_err", "duplicates", "merges",
            "class_acc", "mota", "idf1", "ate", "ms_step"]
    head = "| σ (m) | clutter/frame | method | " + " | ".join(cols) + " |"
    lines = [head, "|" + "---|" * (3 + len(cols))]
    for r in results:
        cells = []
        for c in cols:
            if c in ("count_err", "duplicates", "merges", "ms_step"):
                cells.append(f"{r[c]:.1f} ± {r[c + '_ci95']:.1f}")
            else:
                cells.append(f"{r[c]:.3f} ± {r[c + '_ci95']:.3f}")
        lines.append(f"| {r['position_sigma']} | {r['clutter_rate']} | {r['method']} | "
                     + " | ".join(cells) + " |")
    lines += ["", "Paired over the same seeds, semantic EM − method, association accuracy "
              "(mean ± 95 % t-interval, two-sided p of a one-sample t-test on the differences):", "",
              "| σ (m) | clutter/frame | method | Δ assoc_acc | p |", "|---|---|---|---|---|"]
    for r in results:
        if "semantic_minus_assoc_acc" in r:
            lines.append(f"| {r['position_sigma']} | {r['clutter_rate']} | {r['method']} | "
                         f"{r['semantic_minus_assoc_acc']:+.3f} ± {r['semantic_minus_assoc_acc_ci95']:.3f} | "
                         f"{r['semantic_minus_assoc_acc_p']:.3g} |")
    return "\n".join(lines)


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    sig_ref = 0.2
    clut_ref = 1.0
    for name in METHODS:
        rs = sorted([r for r in results if r["method"] == name
                     and r["clutter_rate"] == clut_ref], key=lambda r: r["position_sigma"])
        axes[0].errorbar([r["position_sigma"] for r in rs], [r["assoc_acc"] for r in rs],
                         yerr=[r["assoc_acc_ci95"] for r in rs], marker="o", capsize=3, label=name)
        rs = sorted([r for r in results if r["method"] == name
                     and r["position_sigma"] == sig_ref], key=lambda r: r["clutter_rate"])
        axes[1].errorbar([r["clutter_rate"] for r in rs], [r["assoc_acc"] for r in rs],
                         yerr=[r["assoc_acc_ci95"] for r in rs], marker="o", capsize=3, label=name)
    axes[0].set_xlabel("detection position σ (m), clutter 1/frame")
    axes[1].set_xlabel(f"clutter detections / frame, σ = {sig_ref} m")
    for ax in axes:
        ax.set_ylabel("association accuracy (95 % CI)")
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def cost_report(rng, quick: bool = False) -> dict:
    """The timing part of the benchmark: E-step cost, the 10 × 5 step against the env render,
    and the per-step cost over a long episode."""
    return {"estep_cost_10lm_5det": estep_cost(rng, reps=5 if quick else 20),
            "step_cost_10lm_5det": step_cost_10x5(steps=30 if quick else 60, repeats=2 if quick else 5),
            "per_step_cost_long_episode": flatness(250 if quick else 500)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small run (< 30 s)")
    ap.add_argument("--seeds", type=int, default=None, help="number of seeds (default 5, quick 2)")
    ap.add_argument("--steps", type=int, default=None, help="steps per sequence")
    ap.add_argument("--features", choices=["synthetic", "encoder"], default="synthetic")
    ap.add_argument("--data", default=None, help="VoxelDataset file for --features encoder")
    ap.add_argument("--out", default=None, help="folder for results.json, results.md, plot PNG")
    ap.add_argument("--cost-only", action="store_true",
                    help="only the cost measurements (E-step, 10x5 step vs env render, long episode): "
                         "a minute, to run on an otherwise idle machine; writes cost.json in --out")
    args = ap.parse_args(argv)
    if args.cost_only:
        t0 = time.perf_counter()
        report = cost_report(np.random.default_rng(123), args.quick)
        report.update(load_average_1min=os.getloadavg()[0], cpu_count=os.cpu_count())
        report["wall_s"] = time.perf_counter() - t0
        print(json.dumps(report, indent=1))
        if args.out:
            atomic_write_text(Path(args.out) / "cost.json", json.dumps(report, indent=1))
        return report

    n_seeds = args.seeds or (2 if args.quick else 5)
    steps = args.steps or (60 if args.quick else 120)
    if args.quick:
        settings = [(0.2, 1.0), (0.2, 2.5)]
    else:
        settings = [(0.1, 1.0), (0.2, 1.0), (0.3, 1.0), (0.2, 0.0), (0.2, 2.5)]
    n_classes = SimConfig().n_classes
    if args.features == "encoder":
        provider, n_classes = encoder_feature_provider(args.data)

        def provider_factory():
            return provider
    else:
        def provider_factory():
            return None  # simulate_sequence draws the synthetic provider from the seed

    t0 = time.perf_counter()
    results = sweep(settings, list(range(n_seeds)), steps, provider_factory, n_classes)
    rng = np.random.default_rng(123)
    report = {
        "features": args.features,
        "seeds": n_seeds,
        "steps": steps,
        "results": results,
        "kbest_vs_exact": kbest_error(10 if args.quick else 40, rng),
        **cost_report(rng, args.quick),
    }
    report["wall_s"] = time.perf_counter() - t0
    print(json.dumps(report, indent=1))
    if args.out:
        out = Path(args.out)
        atomic_write_text(out / "results.json", json.dumps(report, indent=1))
        atomic_write_text(out / "results.md", markdown(results) + "\n")
        plot(results, out / "association_accuracy.png")
    return report


if __name__ == "__main__":
    main()

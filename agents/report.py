"""Evaluation reports: Markdown tables of :func:`agents.stats.summarise` / :func:`agents.stats.paired_differences`
results, and ``results.json`` + ``results.md`` written atomically."""

from __future__ import annotations

import json
import os
from pathlib import Path

from agents.stats import CI_DESCRIPTION, METRIC_TITLES, METRICS, PAIRED_METRICS, paired_differences
from vfe.fileio import atomic_write_text


def _atomic_write(path: Path, text: str) -> None:
    """Kept for the callers of the old ``agents.evaluate._atomic_write``: :func:`vfe.fileio.atomic_write_text`."""
    atomic_write_text(path, text)


def markdown_table(results: dict) -> str:
    """{agent: {"summary": ...}} -> one row per agent, ``mean [low, high]`` per metric."""
    head = "| agent | " + " | ".join(METRIC_TITLES[m] for m in METRICS) + " |"
    rows = [head, "|" + "---|" * (len(METRICS) + 1)]
    for name, r in results.items():
        s = r["summary"]
        cells = [f"{s[m]['mean']:.3f} [{s[m]['ci_low']:.3f}, {s[m]['ci_high']:.3f}]" for m in METRICS]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def paired_table(paired: dict) -> str:
    """Paired differences -> one row per ``ref - other``, ``mean [low, high] p=...`` per metric ('' if none)."""
    if not paired:
        return ""
    head = "| difference | " + " | ".join(METRIC_TITLES[m] for m in PAIRED_METRICS) + " |"
    rows = [head, "|" + "---|" * (len(PAIRED_METRICS) + 1)]
    for name, r in paired.items():
        cells = [f"{r[m]['mean']:+.3f} [{r[m]['ci_low']:+.3f}, {r[m]['ci_high']:+.3f}] p={r[m]['p_value']:.3f}"
                 for m in PAIRED_METRICS]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def failure_counts(results: dict, meta: dict) -> dict:
    """{agent: {"time_outs": n, "wrong_stops": n}}: failed episodes that ran out of the step budget, and
    those that ended by a STOP farther than the success distance from every target object (STOP is the
    only way an episode ends before its budget). Episodes record ``stopped`` since session 17; for older
    files a failure shorter than the env's ``max_steps`` is a wrong STOP (a wrong STOP on the very last
    step then counts as a time-out)."""
    from vfe_env import EnvConfig

    out = {}
    for name, r in results.items():
        env = (meta.get("agent_env") or {}).get(name) or meta.get("env") or {}
        max_steps = int(env.get("max_steps", EnvConfig.max_steps))
        failed = [e for e in r.get("episodes", []) if not e["success"]]
        stops = sum(1 for e in failed if (e["stopped"] if "stopped" in e else e["episode_length"] < max_steps))
        out[name] = {"time_outs": len(failed) - stops, "wrong_stops": stops}
    return out


def failure_table(failures: dict) -> str:
    rows = ["| agent | time-outs | wrong STOPs |", "|---|---|---|"]
    rows += [f"| {name} | {f['time_outs']} | {f['wrong_stops']} |" for name, f in failures.items()]
    return "\n".join(rows) + "\n"


def write_report(results: dict, out: str | os.PathLike, meta: dict, paired: dict | None = None) -> tuple[Path, Path]:
    """results.json and results.md in ``out``; ``paired`` defaults to :func:`agents.stats.paired_differences`.
    The meta's ``ci`` says which interval each metric has."""
    out = Path(out)
    n = next(iter(results.values()))["summary"]["n_episodes"] if results else 0
    if paired is None:
        paired = paired_differences(results)
    failures = failure_counts(results, meta)
    payload = {"meta": {**meta, "ci": CI_DESCRIPTION}, "results": results, "paired": paired, "failures": failures}
    atomic_write_text(out / "results.json", json.dumps(payload, indent=2))
    md = (f"# Evaluation on split={meta.get('split', 'eval')} ({n} episodes, seeds {meta.get('seed')}…, "
          f"features={meta.get('features')})\n\nmean [95% interval: Wilson for Success, Student-t for the others]\n\n"
          + markdown_table(results))
    if paired:
        md += ("\nPaired differences on the same episodes (mean [95% t-interval], paired t-test p):\n\n"
               + paired_table(paired))
    if results:
        md += "\nFailed episodes: time-outs (the step budget ran out) and wrong STOPs (away from every target):\n\n"
        md += failure_table(failures)
    atomic_write_text(out / "results.md", md)
    return out / "results.json", out / "results.md"

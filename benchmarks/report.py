"""Benchmark statistics: success rates with Wilson intervals, percentiles, ROC AUC, summary tables."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence

import numpy as np

__all__ = ["wilson", "auc", "summarize", "format_rate", "GROUP_KEYS"]

#: A summary row per combination of these fields.
GROUP_KEYS: tuple[str, ...] = ("planner", "task")


def wilson(successes: int, n: int, z: float = 1.959964) -> tuple[float, float, float]:
    """Rate and its Wilson score interval (95 % by default): (rate, low, high); NaNs when n = 0."""
    if n <= 0:
        return float("nan"), float("nan"), float("nan")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return p, max(0.0, centre - half), min(1.0, centre + half)


def auc(scores: Sequence[float], labels: Sequence[bool]) -> float:
    """Area under the ROC curve of ``scores`` predicting ``labels`` (ties count half); NaN when one
    class is absent. The Mann-Whitney form: P(score of a success > score of a failure)."""
    s = np.asarray(scores, dtype=float)
    y = np.asarray(labels, dtype=bool)
    pos, neg = s[y], s[~y]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    greater = (pos[:, None] > neg[None, :]).sum()
    ties = (pos[:, None] == neg[None, :]).sum()
    return float((greater + 0.5 * ties) / (len(pos) * len(neg)))


def format_rate(successes: int, n: int) -> str:
    p, lo, hi = wilson(successes, n)
    return "-" if n == 0 else f"{p:.2f} [{lo:.2f}, {hi:.2f}]"


def summarize(rows: Iterable[dict], keys: Sequence[str] = GROUP_KEYS) -> list[dict]:
    """Per group of ``keys``: trials, lift, task success, task-correct (where parts are known), the
    disturbance test, with 95 % Wilson intervals; plan and sim time p50 / p95 (ms)."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        groups[tuple(r.get(k) for k in keys)].append(r)
    out = []
    for key, rs in sorted(groups.items(), key=lambda kv: tuple(str(v) for v in kv[0])):
        n = len(rs)
        known = [r for r in rs if r.get("task_correct") is not None]
        dist = [r for r in rs if isinstance(r.get("disturbance"), dict)]
        entry = dict(zip(keys, key, strict=True))
        entry.update({"trials": n})
        for name, subset, field in (
            ("lift_success", rs, "lifted"),
            ("task_success", rs, "task_success"),
            ("task_correct", known, "task_correct"),
            ("disturbance", dist, None),
        ):
            k = (
                sum(bool(r["disturbance"].get("passed")) for r in subset)
                if field is None
                else sum(bool(r.get(field)) for r in subset)
            )
            p, lo, hi = wilson(k, len(subset))
            entry[name] = None if not subset else round(p, 4)
            entry[f"{name}_ci"] = None if not subset else [round(lo, 4), round(hi, 4)]
            entry[f"{name}_n"] = len(subset)
        for name in ("plan_ms", "sim_ms"):
            v = np.array([r[name] for r in rs if r.get(name) is not None], dtype=float)
            entry[name] = (
                {"p50": round(float(np.percentile(v, 50)), 1), "p95": round(float(np.percentile(v, 95)), 1)}
                if len(v)
                else None
            )
        out.append(entry)
    return out

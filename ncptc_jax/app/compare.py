"""Comparison table (Markdown) with the best value per metric marked."""
from __future__ import annotations

import math

COLUMNS = [
    ("ppb_violations", "PPB violations", min),
    ("ppb_min_margin", "min margin", max),
    ("rmse", "RMSE [rad] (per joint)", min),
    ("settle_time", "settle [s] (per joint)", min),
    ("param_error_final", "param err final", min),
    ("param_time_5pct", "t(param<5%) [s]", min),
    ("param_error_worst_final", "worst param err final", min),  # max_i |theta_hat_i - theta_i| / s_i
    ("param_time_5pct_all", "t(all params<5%) [s]", min),
    ("tau_peak", "peak |tau| [N m]", min),
    ("tau_tv", "TV(tau) [N m/s]", min),
]


def _score(v):
    if v is None:
        return math.inf
    if isinstance(v, list):
        return math.inf if any(x is None for x in v) else sum(v)
    return v


def _fmt(v):
    if v is None:
        return "-"
    if isinstance(v, list):
        return ", ".join(_fmt(x) for x in v)
    if isinstance(v, int):
        return str(v)
    return f"{v:.3g}"


def markdown_table(results: dict) -> str:
    names = list(results)
    lines = ["| controller | " + " | ".join(c[1] for c in COLUMNS) + " |",
             "|---" * (len(COLUMNS) + 1) + "|"]
    best = {}
    for key, _, pick in COLUMNS:
        scores = {n: _score(results[n].get(key)) for n in names}
        if pick is max:
            scores = {n: (-s if s is not None and s != math.inf else math.inf) for n, s in scores.items()}
        b = min(scores.values())
        best[key] = {n for n, s in scores.items() if s == b and s != math.inf}
    for n in names:
        cells = []
        for key, _, _ in COLUMNS:
            s = _fmt(results[n].get(key))
            if key == "param_error_worst_final" and results[n].get("param_worst_name"):
                s += f" ({results[n]['param_worst_name']})"
            cells.append(f"**{s}**" if n in best[key] else s)
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Bold: best in the column (sum over joints for per-joint columns). "
                 "Where a baseline is bold, it beats NCLPTC on that metric. "
                 "Param err: ||theta_hat - theta|| / ||theta||; worst param err: max_i |theta_hat_i - theta_i| / s_i "
                 "(its parameter in brackets), s_i = max(|theta_i|, 1e-3 max_j |theta_j|); "
                 "t(all params<5%): from when every parameter stays within 5 % of s_i.")
    return "\n".join(lines) + "\n"

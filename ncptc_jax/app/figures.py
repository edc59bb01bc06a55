"""Figures as PNG: the paper's Figs. 3-9 for one run or a comparison.

Every figure is a `matplotlib.figure.Figure` of its own, rendered to PNG by savefig's
Agg printer: no pyplot, no figure manager, and matplotlib's backend (a notebook's
interactive one, MPLBACKEND) is neither read nor switched."""
from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from ncptc_jax.app.io import atomic_savefig


def subplots(nrows: int = 1, ncols: int = 1, *, figsize=None, **kw):
    """(fig, axes) as pyplot.subplots returns them, on a standalone Figure (no pyplot)."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **kw)


def save_png(fig, path):
    """Lay the figure out and write it as PNG (110 dpi), atomically."""
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=110)


def run_figures(arrs: dict, outdir, param_names, title=""):
    """Errors in their bounds, parameter estimates, ||theta_hat||, torques. arrs: the npz dict."""
    outdir.mkdir(parents=True, exist_ok=True)
    t, e = arrs["t"], arrs["q"] - arrs["q_d"]
    n = e.shape[1]
    fig, ax = subplots(n, 1, figsize=(7, 2.4 * n), sharex=True, squeeze=False)
    for j in range(n):
        a = ax[j, 0]
        a.plot(t, e[:, j], label=f"e{j + 1}")
        a.plot(t, arrs["lower"][:, j], "k--", lw=0.8, label="bounds")
        a.plot(t, arrs["upper"][:, j], "k--", lw=0.8)
        a.set_ylabel(f"e{j + 1} [rad]")
        a.legend(loc="upper right", fontsize=8)
    ax[-1, 0].set_xlabel("t [s]")
    ax[0, 0].set_title(f"{title} tracking errors and performance bounds")
    save_png(fig, outdir / "errors.png")

    th, theta = arrs["theta_hat"], arrs["theta"]
    th = th[:, :len(theta)] if th.shape[1] > len(theta) else th  # learning.bias_terms: the arm's part
    if th.shape[1] == len(theta) and th.shape[1] > 0:
        m = len(theta)
        cols = min(4, m)
        rows = int(np.ceil(m / cols))
        fig, ax = subplots(rows, cols, figsize=(3 * cols, 2.2 * rows), squeeze=False)
        for i in range(rows * cols):
            a = ax[i // cols, i % cols]
            if i >= m:
                a.axis("off")
                continue
            a.plot(t, th[:, i], label="estimate")
            a.axhline(theta[i], color="k", ls="--", lw=0.8, label="true")
            a.set_title(param_names[i] if i < len(param_names) else f"theta{i + 1}", fontsize=8)
        ax[0, 0].legend(fontsize=7)
        save_png(fig, outdir / "parameters.png")
        fig, a = subplots(figsize=(7, 2.8))
        a.plot(t, np.linalg.norm(th, axis=1), label="||theta_hat||")
        a.axhline(np.linalg.norm(theta), color="k", ls="--", lw=0.8, label="||theta||")
        a.set_xlabel("t [s]")
        a.legend()
        save_png(fig, outdir / "theta_norm.png")
        _param_errors_figure(t, th, theta, param_names, outdir / "param_errors.png", title)

    fig, ax = subplots(n, 1, figsize=(7, 2.2 * n), sharex=True, squeeze=False)
    for j in range(n):
        ax[j, 0].plot(t, arrs["tau"][:, j])
        ax[j, 0].set_ylabel(f"tau{j + 1} [N m]")
    ax[-1, 0].set_xlabel("t [s]")
    save_png(fig, outdir / "torques.png")


def _param_errors_figure(t, th, theta, param_names, path, title=""):
    """Each parameter's relative error |theta_hat_i - theta_i| / s_i (metrics.param_scale)
    on a log scale, the 5 % line, and the worst one at the end highlighted."""
    from ncptc_jax.sim.metrics import param_relative_errors, param_scale

    m = len(theta)
    names = [param_names[i] if i < len(param_names) else f"theta{i + 1}" for i in range(m)]
    rel = param_relative_errors(th, theta)
    worst = int(np.argmax(rel[-1]))
    plot = np.where(np.isfinite(rel), np.maximum(rel, 1e-9), np.nan)  # 0 -> floor; non-finite: gaps
    floored = np.abs(theta) < param_scale(theta)
    fig, a = subplots(figsize=(8, 3.6))
    for i in range(m):
        lab = names[i] + (" (s = 1e-3 max|theta|)" if floored[i] else "")
        if i == worst:
            continue
        a.semilogy(t, plot[:, i], lw=0.9, alpha=0.75, label=lab if m <= 16 else None)  # many: unlabelled
    fin = rel[-1, worst]
    a.semilogy(t, plot[:, worst], color="k", lw=2.2,
               label=f"worst: {names[worst]}" + (f" ({fin:.2g})" if np.isfinite(fin) else " (non-finite)")
               + (" (s = 1e-3 max|theta|)" if floored[worst] else ""))
    a.axhline(0.05, color="r", ls="--", lw=1, label="5 %")
    a.set_xlabel("t [s]")
    a.set_ylabel("|theta_hat_i - theta_i| / s_i")
    a.set_title(f"{title} per-parameter relative error, s_i = max(|theta_i|, 1e-3 max_j |theta_j|)", fontsize=9)
    a.legend(fontsize=7, ncol=2 if 8 < m <= 16 else 1, loc="center left", bbox_to_anchor=(1.01, 0.5))
    save_png(fig, path)


def comparison_figures(runs: dict, outdir):
    """runs: {name: arrs}. Errors of all controllers with the bounds (Figs. 3/4),
    ||theta_hat|| of the learning controllers (Fig. 6), inputs per controller and joint (Figs. 7/9)."""
    outdir.mkdir(parents=True, exist_ok=True)
    any_arr = next(iter(runs.values()))
    t = any_arr["t"]
    n = any_arr["q"].shape[1]
    # left: e with the bounds (Figs. 3/4); right: |e| on a log scale against the nearer
    # bound, where steady states that look like a flat 0 on the left differ by decades
    fig, ax = subplots(n, 2, figsize=(13, 2.6 * n), sharex=True, squeeze=False)
    for j in range(n):
        a, b = ax[j, 0], ax[j, 1]
        for name, r in runs.items():
            e = (r["q"] - r["q_d"])[:, j]
            a.plot(t, e, lw=1, label=name)
            b.semilogy(t, np.abs(e) + 1e-12, lw=1, label=name)
        a.plot(t, any_arr["lower"][:, j], "k--", lw=0.8, label="bounds")
        a.plot(t, any_arr["upper"][:, j], "k--", lw=0.8)
        b.semilogy(t, np.minimum(-any_arr["lower"][:, j], any_arr["upper"][:, j]), "k--", lw=0.8, label="nearer bound")
        hi = 1.5 * max(np.max(np.abs(any_arr["lower"][:, j])), np.max(np.abs(any_arr["upper"][:, j])))
        a.set_ylim(-hi, hi)
        a.set_ylabel(f"e{j + 1} [rad]")
        b.set_ylabel(f"|e{j + 1}| [rad]")
        b.set_ylim(1e-9, None)
    ax[0, 0].legend(fontsize=7, ncol=3)
    ax[-1, 0].set_xlabel("t [s]")
    ax[-1, 1].set_xlabel("t [s]")
    save_png(fig, outdir / "errors_all.png")

    fig, a = subplots(figsize=(8, 3))
    for name, r in runs.items():
        if r["learns"]:
            a.plot(t, np.linalg.norm(r["theta_hat"], axis=1), label=name)
    a.axhline(np.linalg.norm(any_arr["theta"]), color="k", ls="--", lw=0.8, label="||theta||")
    a.set_xlabel("t [s]")
    a.set_ylabel("||theta_hat||")
    a.legend(fontsize=8)
    save_png(fig, outdir / "theta_norm_all.png")

    k = len(runs)
    fig, ax = subplots(k, n, figsize=(4 * n, 1.9 * k), sharex=True, squeeze=False)
    for i, (name, r) in enumerate(runs.items()):
        for j in range(n):
            ax[i, j].plot(t, r["tau"][:, j], lw=0.8)
            ax[i, j].set_title(f"{name}: tau{j + 1}", fontsize=8)
    save_png(fig, outdir / "torques_all.png")


def latency_figure(lat_us, period_us, path, title=""):
    """Histogram (log counts) of the controller's compute time per step against the period,
    and the compute time over the run."""
    lat_us = np.asarray(lat_us)
    fig, ax = subplots(1, 2, figsize=(10, 3.4))
    hi = max(float(lat_us.max()), period_us) * 1.05
    ax[0].hist(lat_us, bins=np.linspace(0.0, hi, 120), color="C0")
    ax[0].set_yscale("log")
    ax[0].axvline(period_us, color="r", ls="--", label=f"period {period_us:.0f} us")
    for q, ls in ((50, ":"), (99, "-."), (99.9, "--")):
        ax[0].axvline(np.percentile(lat_us, q), color="k", ls=ls, lw=0.8, label=f"p{q:g} {np.percentile(lat_us, q):.0f} us")
    ax[0].set_xlabel("compute time per step [us]")
    ax[0].set_ylabel("steps")
    ax[0].legend(fontsize=7)
    ax[1].plot(np.arange(len(lat_us)) * period_us * 1e-6, lat_us, lw=0.4)
    ax[1].axhline(period_us, color="r", ls="--")
    ax[1].set_yscale("log")
    ax[1].set_xlabel("t [s]")
    ax[1].set_ylabel("compute time [us]")
    fig.suptitle(title, fontsize=9)
    save_png(fig, path)


def tuning_curves_figure(curves: dict, path, title=""):
    """Best held-out cost so far of each tuning method against its budget spent (forward-
    rollout equivalents, left) and against its own wall time (right) (tuning.json
    `curves`: {method: [[fre, wall_s, heldout_cost or None], ...]})."""
    fig, axes = subplots(1, 2, figsize=(10.0, 3.6), sharey=True)
    for i, (method, pts) in enumerate(curves.items()):
        pts = [p for p in pts if p[2] is not None]
        if not pts:
            continue
        fre, wall, c = zip(*pts)
        axes[0].step(fre, c, where="post", label=method, color=f"C{i}")
        axes[1].step(wall, c, where="post", label=method, color=f"C{i}")
    axes[0].set_xlabel("budget spent [forward-rollout equivalents]")
    axes[1].set_xlabel("wall time of the method [s]")
    axes[0].set_ylabel("held-out cost of the best so far")
    for a in axes:
        a.set_yscale("log")
        a.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    save_png(fig, path)


def heldout_spread_figure(results: dict, path, title=""):
    """The fair comparison's held-out spread (comparison_tuned.json `controllers`): per
    controller, paper and tuned gains side by side on a log scale; a bar to the mean, a
    +- one standard deviation error bar, the min-max range as a thin line and, where the
    entry has them (`costs`), every held-out rollout as a dot; the count of rollouts with
    a bound violation above each."""
    names = list(results)
    fig, a = subplots(figsize=(max(6.4, 1.1 * len(names) + 2), 3.8))
    for j, which in enumerate(("paper", "tuned")):
        for i, n in enumerate(names):
            s = results[n][which]
            if s.get("cost_mean") is None:
                continue
            x = i + (j - 0.5) * 0.36
            col = f"C{j}"
            a.vlines(x, s["cost_min"], s["cost_max"], color=col, lw=0.8)
            lo = max(s["cost_mean"] - s["cost_std"], s["cost_min"])
            a.errorbar(x, s["cost_mean"], yerr=[[s["cost_mean"] - lo], [s["cost_std"]]], fmt="o", color=col,
                       ms=5, capsize=3, label=("paper gains" if j == 0 else "tuned gains") if i == 0 else None)
            if s.get("costs"):
                c = np.asarray([v for v in s["costs"] if v is not None and np.isfinite(v)], float)
                a.plot(np.full(c.size, x + 0.08), c, ".", color=col, ms=2, alpha=0.5)
            a.annotate(f"{s['rollouts_with_violations']}/{s['rollouts']}", (x, s["cost_max"]),
                       textcoords="offset points", xytext=(0, 3), ha="center", fontsize=6, color=col)
    a.set_xticks(range(len(names)))
    a.set_xticklabels(names, fontsize=8, rotation=15)
    a.set_yscale("log")
    a.set_ylabel("held-out cost per rollout")
    a.legend(fontsize=8)
    a.set_title(title + ("; " if title else "") + "mean ± std, min–max, rollouts violating / held-out", fontsize=8)
    save_png(fig, path)

"""Writes the study notebooks (run after editing; the executed .ipynb files are committed).

    python notebooks/_build_notebooks.py            # write the six notebooks (no outputs)
    python notebooks/_build_notebooks.py --execute  # and execute them at full settings, in place

Each notebook states its question, uses only the public API (`import ncptc_jax as nc`) and
ends with what it found at the full settings (FINDINGS below, written from the executed
outputs that are committed with it). NCPTC_SHORT=1 switches to the short settings that CI
executes (tests/test_notebooks.py); the findings are about the full settings.
"""
import sys
from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).resolve().parent

HEAD = """import os
import numpy as np
import matplotlib.pyplot as plt
import ncptc_jax as nc
SHORT = os.environ.get("NCPTC_SHORT", "0") == "1"   # short settings for CI"""

NB = {
"01_reproduce_paper": dict(
title="Reproducing the paper: Case 1 and Case 2, all controllers (Figs. 3-9)",
question="""**Question.** On the paper's two 2-link cases, with the paper's gains, does NCLPTC keep every
joint error inside its prescribed performance bounds, settle faster than the baselines, and
identify every parameter by the predefined time T_f? The baselines are our reconstructions
(docs/baselines.md) with the paper's gains; a comparison at tuned gains is in `03_gain_tuning`.""",
cells=[
"""H = {"case1_regulation": 1.5 if SHORT else 7.0, "case2_tracking": 1.5 if SHORT else 8.0}
results = {}
for case, horizon in H.items():
    c = nc.load_config(case, {"run.horizon": horizon})
    results[case] = {}
    for name in c["controller"]["compare"]:
        b, tr, _ = nc.simulate(c, name)
        results[case][name] = (b, tr, nc.run_metrics(c, b, tr))""",
"""from IPython.display import Markdown, display
for case, runs in results.items():
    display(Markdown(f"### {case}\\n" + nc.markdown_table({n: m for n, (_, _, m) in runs.items()})))""",
"""# errors against the bounds (Figs. 3/4): linear, and |e| on a log scale where the steady states differ
for case, runs in results.items():
    fig, ax = plt.subplots(2, 2, figsize=(12, 5), sharex=True)
    for name, (b, tr, m) in runs.items():
        e = tr.record.q - tr.record.q_d
        for j in range(2):
            ax[j, 0].plot(tr.record.t, e[:, j], label=name, lw=1)
            ax[j, 1].semilogy(tr.record.t, np.abs(e[:, j]) + 1e-9, label=name, lw=1)
    for j in range(2):
        ax[j, 0].plot(tr.record.t, tr.record.lower[:, j], "k--", lw=0.8)
        ax[j, 0].plot(tr.record.t, tr.record.upper[:, j], "k--", lw=0.8)
        ax[j, 0].set_ylim(-1.5 * tr.record.upper[:, j].max(), 1.5 * tr.record.upper[:, j].max())
        ax[j, 1].semilogy(tr.record.t, np.minimum(-tr.record.lower[:, j], tr.record.upper[:, j]), "k--", lw=0.8)
        ax[j, 0].set_ylabel(f"e{j + 1} [rad]")
    ax[0, 0].legend(ncol=3, fontsize=7); ax[0, 0].set_title(f"{case}: errors and bounds")
    ax[0, 1].set_title("|e| (log) and the nearer bound"); ax[1, 0].set_xlabel("t [s]"); ax[1, 1].set_xlabel("t [s]")
    plt.show()""",
"""# identification per parameter (Figs. 5, 6, 8): NCLPTC's relative error of each parameter
for case, runs in results.items():
    b, tr, m = runs["nclptc"]
    rel = np.abs(tr.record.theta_hat - b.theta) / np.maximum(np.abs(b.theta), 1e-12)
    plt.figure(figsize=(9, 3))
    for i, name in enumerate(b.param_names):
        plt.semilogy(tr.record.t, rel[:, i] + 1e-12, label=name)
    plt.axhline(0.05, color="k", ls=":", label="5 %")
    if m["Tf_bound"] is not None:
        plt.axvline(m["Tf_bound"], color="k", ls="--", label="T_f bound")
    plt.legend(ncol=4, fontsize=7); plt.title(f"{case}: NCLPTC, |theta_hat_i - theta_i| / |theta_i|"); plt.show()
    print(case, "every parameter within 5 % from t =", m["param_time_5pct_all"], "s; worst at the end:",
          m["param_worst_name"], f"{m['param_error_worst_final']:.2%}", "; T_f bound:", m["Tf_bound"])""",
]),
"02_interval_excitation": dict(
title="Interval versus persistent excitation",
question="""**Question.** The learning law converges under *interval* excitation (IE: the frozen excitation
matrix has λ_min ≥ σ on one window) rather than persistent excitation. How large does λ_min
of the (normalised) excitation matrix get on the paper's step references and on a
persistently exciting sum of sines, and how fast does each parameter converge in each case?""",
cells=[
"""H = 1.5 if SHORT else 6.0
refs = {
    "steps (the paper's)": {},
    "sines (persistent)": {"reference.kind": "sines", "reference.offset": [0.0, 0.0], "reference.freq": [2.0, 3.7],
                           "reference.amp": [[0.3, 0.1], [0.2, 0.2]], "reference.phases": [[0.0, 1.0], [0.5, 2.0]]},
}
out = {}
for name, over in refs.items():
    c = nc.load_config("case1_regulation", {"run.horizon": H, "learning.freeze": "best", **over})
    b, tr, _ = nc.simulate(c)
    out[name] = (b, tr, nc.run_metrics(c, b, tr))
    m = out[name][2]
    print(f"{name}: IE time {m['ie_time']}, lambda_min(final) {m['lambda_min_final']:.3g}, every parameter "
          f"within 5 % from {m['param_time_5pct_all']}, worst final {m['param_worst_name']} {m['param_error_worst_final']:.2%}")""",
"""fig, ax = plt.subplots(1, 2, figsize=(12, 3.5))
for name, (b, tr, m) in out.items():
    ax[0].semilogy(tr.record.t, np.maximum(tr.record.lambda_min, 1e-12), label=name)
    rel = np.abs(tr.record.theta_hat - b.theta) / np.maximum(np.abs(b.theta), 1e-12)
    ax[1].semilogy(tr.record.t, rel.max(axis=1) + 1e-12, label=name + " (worst parameter)")
ax[0].axhline(out["steps (the paper's)"][0].params.gains.learn.sigma, color="k", ls=":", label="sigma")
ax[0].set_title("lambda_min of the normalised frozen excitation matrix")
ax[1].axhline(0.05, color="k", ls=":", label="5 %"); ax[1].set_title("worst relative parameter error")
for a in ax: a.legend(fontsize=8); a.set_xlabel("t [s]")
plt.show()""",
]),
"03_gain_tuning": dict(
title="Gain tuning: the paper's gains against tuned ones, gradients against black boxes",
question="""**Question.** Starting from the paper's Case 1 gains, how far do the gradient tuner, random
search and CMA-ES lower the held-out cost (tracking, effort, torque variation, a barrier on the
bound margin) at the same budget in forward-rollout equivalents, while the predefined-time
constraints ω ≥ 1/(k(ι−1)) + e^{λ/2e}/k and ι > 1 hold at every candidate (docs/tuning.md)?""",
cells=[
"""c = nc.load_config("case1_regulation", {"tuning.budget": 1280.0})   # the shipped table at half its budget
if SHORT:
    c = nc.load_config("case1_regulation", {"tuning.budget": 24.0, "tuning.batch": 2, "tuning.heldout": 2,
                                            "tuning.horizon": 0.1, "tuning.screen": 2,
                                            "tuning.grad_mode": "reverse",  # one gradient program to compile:
                                            "tuning.surrogate_width": 0.5})  # one mode, one surrogate
res = nc.tune_gains(c)
h0 = res["initial"]["heldout"]["cost"]
print(f"gradients: {res['gradient']['mode']} mode, one gradient = {res['gradient']['grad_fre']:.2f} forward rollouts")
for m, r in res["methods"].items():
    print(f"{m:8s} held-out {h0:.4g} -> {r['heldout']['cost']:.4g} ({r['spent']:.0f} FRE, {r['wall_s']:.0f} s), "
          f"held-out violations {r['heldout']['ppb_violations']}, margins omega {r['omega_margin']:.3g} iota {r['iota_margin']:.3g}")
print("selected (lowest training cost):", res["selected_method"], res["final_gains"])""",
"""fig, ax = plt.subplots(1, 3, figsize=(15, 3.5))
for m, pts in res["curves"].items():
    pts = [p for p in pts if p[2] is not None]
    ax[0].step([p[0] for p in pts], [p[2] for p in pts], where="post", label=m)
    ax[1].step([p[1] for p in pts], [p[2] for p in pts], where="post", label=m)
ax[0].set_xlabel("budget spent [forward-rollout equivalents]"); ax[1].set_xlabel("wall time [s]")
ax[0].set_ylabel("held-out cost of the best so far"); ax[0].legend()
tr = res["methods"]["gradient"].get("trace", [])
ax[2].plot([r["it"] for r in tr], [r["surrogate"][0] for r in tr], label="surrogate (softsat) at the iterate")
ev = [r for r in tr if "train_after" in r]
ax[2].plot([r["it"] + 1 for r in ev], [r["train_after"][0] for r in ev], "o", label="training cost (sat, as configured)")
ax[2].set_xlabel("gradient iteration"); ax[2].legend(fontsize=8)
plt.tight_layout(); plt.show()""",
"""# the constraint surface: omega's bound over (mu, iota) for k = 5
mu = np.linspace(0.2, 3, 100); iota = np.linspace(1.05, 4, 100)
M, I = np.meshgrid(mu, iota)
plt.contourf(M, I, np.log10(np.asarray(nc.omega_bound(5.0, I * (1 + M), M))), 30); plt.colorbar(label="log10 omega bound")
plt.xlabel("mu"); plt.ylabel("iota = lam / (1 + mu)"); plt.show()""",
]),
"04_monte_carlo": dict(
title="Monte Carlo with vmap: initial conditions and payloads",
question="""**Question.** Away from the paper's single initial condition: over many initial errors (up to
90 % of the initial bound, either sign) and payloads (±30 % on every parameter), how often
does NCLPTC leave the bounds on Case 1, and how well does it identify the parameters? One
`vmap`ped rollout runs the whole batch.""",
cells=[
"""import jax, jax.numpy as jnp
N = 64 if SHORT else 4096
H = 0.5 if SHORT else 3.0
c = nc.load_config("case1_regulation", {"run.horizon": H, "run.record_every": int(round(H / 0.001))})
b = nc.build(c)
k1, k2 = jax.random.split(jax.random.PRNGKey(0))
p = nc.batch_params(b.params, N)
q_d0 = b.params.q0 - jnp.asarray(c["initial"]["e0"], b.dtype)
e0 = (b.params.q0 - q_d0) * jax.random.uniform(k1, (N, 2), minval=-0.9, maxval=0.9, dtype=b.dtype)
pay = jax.random.uniform(k2, (N, 1), minval=0.7, maxval=1.3, dtype=b.dtype)
p = p._replace(q0=q_d0 + e0, plant_params=p.plant_params * pay, plant_params_after=p.plant_params * pay)
tr = jax.block_until_ready(nc.make_rollout(b.scenario, batched=True)(p))
met = jax.tree_util.tree_map(np.asarray, tr.metrics)
theta = np.asarray(p.plant_params)
rel = np.abs(np.asarray(tr.theta_hat_final) - theta) / np.abs(theta)   # per parameter, per run
print(f"{N} runs: {np.mean(met.violations > 0) * 100:.1f} % leave a bound; worst parameter error per run: "
      f"median {np.median(rel.max(1)):.2%}, 95th percentile {np.percentile(rel.max(1), 95):.2%}")
for i, name in enumerate(b.param_names):
    print(f"  {name:4s} median {np.median(rel[:, i]):.2%}  95th {np.percentile(rel[:, i], 95):.2%}")""",
"""fig, ax = plt.subplots(1, 3, figsize=(13, 3.2))
ax[0].hist(met.min_margin, 40); ax[0].set_title("smallest bound margin per run")
ax[1].hist(np.log10(rel.max(1) + 1e-12), 40); ax[1].set_title("log10 worst final parameter error")
ax[2].hist(np.sqrt(met.ise.sum(1) / H), 40); ax[2].set_title("RMS tracking error [rad]")
plt.show()""",
]),
"05_nlink_mjx": dict(
title="n-link arms in MJX: base parameters and convergence",
question="""**Question.** For the shipped 6-joint DENSO VP-6242 and 7-joint Franka Panda: is the automatically
derived regressor exact against MuJoCo's inverse dynamics, how many base parameters do the
arms have, and how does NCLPTC track and identify on the VP-6242 stepped in MJX?""",
cells=[
"""import jax.numpy as jnp, mujoco
for name in ["vp6242", "panda"]:
    a = nc.arm_from_mjcf(name)
    m = mujoco.MjModel.from_xml_string(a.controller_arm.xml); d = mujoco.MjData(m)
    rng = np.random.default_rng(0); worst = 0.0
    for _ in range(3 if SHORT else 20):
        q, qd, acc = (rng.uniform(-3, 3, a.n) for _ in range(3))
        d.qpos[:], d.qvel[:], d.qacc[:] = q, qd, acc; mujoco.mj_inverse(m, d)
        Y = a.base_regressor(jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qd), jnp.asarray(acc))
        worst = max(worst, float(np.abs(np.asarray(Y) @ a.theta_base - d.qfrc_inverse).max()))
    print(f"{name}: n = {a.n}, full parameters {a.m_full}, base parameters {a.r}, "
          f"max |Y theta - mj_inverse| = {worst:.1e} N m")""",
"""H = 0.05 if SHORT else 4.0
c = nc.load_config("vp6242_tracking", {"run.horizon": H} if SHORT else {})
b, tr, wall = nc.simulate(c)
m = nc.run_metrics(c, b, tr)
for k in ["ppb_violations", "ppb_min_margin", "rmse", "param_error_final", "param_error_worst_final",
          "param_worst_name", "param_time_5pct_all"]:
    print(f"{k:24s} {m[k]}")
print(f"wall {wall:.0f} s (compilation included)")
e = tr.record.q - tr.record.q_d
fig, ax = plt.subplots(1, 2, figsize=(12, 3.2))
ax[0].plot(tr.record.t, e); ax[0].set_title("VP-6242 (MJX): joint errors [rad]")
rel = np.abs(tr.record.theta_hat - b.theta) / np.maximum(np.abs(b.theta), 1e-3 * np.abs(b.theta).max())
ax[1].semilogy(tr.record.t, np.median(rel, 1), label="median parameter")
ax[1].semilogy(tr.record.t, rel.max(1), label="worst parameter")
ax[1].legend(); ax[1].set_title("base-parameter relative error"); plt.show()""",
]),
"06_robustness": dict(
title="Robustness: the fault matrix on the paper's cases",
question="""**Question.** Off the paper's nominal conditions -- bounded disturbances, measurement noise,
control delay, torque saturation, a payload change, a wrong initial model -- does NCLPTC
stay inside the bounds, and what happens to the parameter estimate? Each row is one shipped
fault config (`configs/faults/`).""",
cells=[
"""rows = {}
for name in [n for n in nc.shipped_names() if n.startswith("faults/")]:
    c = nc.load_config(name, {"run.horizon": 0.5} if SHORT else {})
    b, tr, _ = nc.simulate(c)
    m = nc.run_metrics(c, b, tr)
    short = name[len("faults/"):]
    rows[short] = m
    print(f"{short:20s} violations {m['ppb_violations']:5d}  first {m['ppb_first_violation']}  "
          f"min margin {m['ppb_min_margin']:.3g}  worst param error {m['param_error_worst_final']:.1%} "
          f"({m['param_worst_name']})  peak tau {[round(x, 1) for x in m['tau_peak']]}")""",
"""names = list(rows)
fig, ax = plt.subplots(1, 2, figsize=(12, 3.5))
ax[0].barh(names, [max(rows[n]["ppb_violations"], 0.5) for n in names]); ax[0].set_xscale("log")
ax[0].set_title("bound-violation steps (log; 0 drawn as 0.5)")
ax[1].barh(names, [rows[n]["param_error_worst_final"] for n in names]); ax[1].set_xscale("log")
ax[1].set_title("worst final parameter error")
plt.tight_layout(); plt.show()""",
]),
}

# What each notebook found at its full settings, from the executed outputs committed with it.
FINDINGS = {
    "01_reproduce_paper": """Case 1 (7 s): NCLPTC keeps the bounds (0 violations, smallest margin 0.196) and settles first (0.25 s / 0.001 s), as the paper claims; composite learning also keeps them, with a lower RMSE (9.5 / 1.0 mrad against 11.2 / 1.7) and a better identification (every parameter within 5 % from 0.09 s; NCLPTC's joint-2 friction f2 still ends 6.9 % off, so "every parameter within 5 % by T_f = 2.1 s" does not hold on Case 1). FTSMC, FTSMPPC and Slotine-Li leave the bounds on 6 545, 6 718 and 1 476 of 7 000 steps and GCLFTC on 223; FTSMPPC's joint 2 sags (RMSE 0.25 rad, 1.64 rad with the paper's recovery policy 'none'): its feedback is scaled by the nominal inertia and is weaker than the nominal model's gravity error (docs/baselines.md). Case 2 (8 s): NCLPTC, FTSMC, FTSMPPC, GCLFTC and composite learning all keep the bounds, Slotine-Li does not (2 422 steps); every NCLPTC parameter is within 5 % from 2.84 s, after its T_f bound of 2.3 s; composite learning again tracks and identifies best. With the paper's gains NCLPTC is the safest of the paper's four controllers, but not better than composite learning on these cases; `03_gain_tuning` and issue 18 make the comparison at tuned gains.""",
    "02_interval_excitation": """Neither reference reaches interval excitation at sigma = 0.06. The excitation level is dimensionless (lambda_min of the normalised window matrix over its mean eigenvalue, docs/method.md §12.13) and ends at 4.7e-5 for the steps and 1.4e-4 for the sines (the windows freeze = "best" kept), so `ie_time` is null in both and the theorem's premise is never met: the least excited combination of relative parameter errors carries 1e-4 of the average excitation. Yet every parameter is within 5 % from 0.30 s (steps) and 0.43 s (sines) and ends within 0.56 % and 0.04 %: the least-squares content of the window identifies the parameters long before a test at this sigma could pass. Raising the level needs references designed to excite (issue 15).""",
    "03_gain_tuning": """From the paper's Case 1 gains, at half the shipped budget (1 280 forward-rollout equivalents per method, 2 s rollouts, training batch 8, held-out batch 32), the gradient tuner (forward mode, one gradient = 4.4 forward rollouts here) lowers the held-out cost from 6.72e-4 to 4.89e-4, CMA-ES to 4.88e-4 and random search to 5.33e-4, each with 0 held-out violations and positive margins on both predefined-time constraints (omega 0.004 and iota 0.18 for the gradient's gains). The gradient's and CMA-ES's results are within 0.2 % of each other: at six variables the two are equivalent here (docs/tuning.md: where the gradient wins and where it does not). tuned.toml takes CMA-ES's gains (the lowest training cost).""",
    "04_monte_carlo": """Over 4 096 initial errors (up to 90 % of the initial bound, either sign) and payloads (every parameter x 0.7-1.3), 3 s each, no run leaves a bound. Six of the seven parameters end within 2.5 % in 95 % of the runs (medians 0.00-0.09 %); the friction f2 of joint 2 does not (median 2.0 %, 95th percentile 87 %): where the initial error is small joint 2 hardly moves and f2 is not excited, so the worst parameter of a run is almost always f2.""",
    "05_nlink_mjx": """The automatically derived base regressor matches MuJoCo's `mj_inverse` to 1.8e-6 N m on the VP-6242 (46 base of 72 full parameters) and 7.2e-6 N m on the Panda (55 of 84) at random states, in float32. On the VP-6242 stepped in MJX for 4 s, NCLPTC keeps every joint inside its bounds (smallest margin 0.29, RMSE 5-12 mrad), but the identification is incomplete: the base-parameter norm error ends at 12 % and the worst base parameter (base33, the elbow's Izz combination) at 195 %; at no time are all within 5 %. The shipped three-sine reference excites the 46 base parameters weakly; optimised excitation references are issue 15.""",
    "06_robustness": """With the default recovery policy ('reinit', docs/method.md §12.21), the delay, mismatch, noise and saturation faults keep the bounds on both cases. The bounded disturbances (0.5-1.5 N m on joint 1, 0.2-0.5 N m on joint 2) still leave them, on 3 448 of 7 000 steps (Case 1) and 4 439 of 8 000 (Case 2), against 6 276 and 7 198 with the paper's policy ('none'), and bias the estimate (worst parameter 100 % off). After the payload change (x 1.3 at 2 s) the error leaves the bounds for good (4 896 / 1 546 steps): the frozen excitation data hold theta_hat at the old parameters (29 % / 23 % off) and the resulting steady error (9 mrad on Case 1) is wider than the 4 mrad steady band, so each restarted function is left again once it has shrunk. What still fails is therefore learning under a persistent disturbance or a changed payload (issue 19), not the position feedback after a crossing.""",
}


def notebook(name):
    spec = NB[name]
    nb = nbf.v4.new_notebook()
    cells = [nbf.v4.new_markdown_cell(f"# {spec['title']}\n\n{spec['question']}\n\n"
                                      "Executed at the full settings; `NCPTC_SHORT=1` gives the short ones CI runs."),
             nbf.v4.new_code_cell(HEAD)] + [nbf.v4.new_code_cell(c) for c in spec["cells"]]
    if FINDINGS.get(name):
        cells.append(nbf.v4.new_markdown_cell("**Findings (full settings).** " + FINDINGS[name]))
    nb.cells = cells
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    return nb


def main(argv):
    names = [a for a in argv if not a.startswith("--")] or list(NB)
    for name in names:
        nb = notebook(name)
        if "--execute" in argv:
            from nbclient import NotebookClient

            NotebookClient(nb, timeout=3600, kernel_name="python3", resources={"metadata": {"path": str(HERE)}}).execute()
        nbf.write(nb, HERE / f"{name}.ipynb")
        print("wrote", name)


if __name__ == "__main__":
    main(sys.argv[1:])

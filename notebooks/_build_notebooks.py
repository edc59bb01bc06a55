"""Writes the study notebooks (run once after editing; the .ipynb files are committed).
Each notebook reads NCPTC_SHORT=1 to switch to short settings (CI executes them so)."""
import nbformat as nbf

HEAD = """import os, numpy as np, matplotlib.pyplot as plt
SHORT = os.environ.get("NCPTC_SHORT", "0") == "1"   # short settings for CI
from ncptc_jax.app import config, api
ROOT = os.path.abspath(os.path.join(os.getcwd(), ".."))
def cfg(name, horizon=None, **over):
    c = config.load(os.path.join(ROOT, "configs", f"{name}.toml"))
    if horizon is not None:
        c["run"]["horizon"] = horizon
        c["learning"]["T_e"] = min(c["learning"]["T_e"], horizon)
    for k, v in over.items():
        s, f = k.split("."); c[s][f] = v
    return c"""

NB = {
"01_reproduce_paper": ("Reproducing the paper: Case 1 and Case 2, all controllers (Figs. 3-9)", [
"""H1 = 1.5 if SHORT else 7.0
H2 = 1.5 if SHORT else 8.0
names = ["nclptc", "ftsmc", "ftsmppc", "gclftc", "slotine_li", "composite_learning"]
results = {}
for case, H in [("case1_regulation", H1), ("case2_tracking", H2)]:
    c = cfg(case, H)
    results[case] = {}
    for n in names:
        b, tr, _ = api.simulate(c, n)
        results[case][n] = (b, tr, api.run_metrics(c, b, tr))""",
"""for case, runs in results.items():
    fig, ax = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    for n, (b, tr, m) in runs.items():
        e = tr.record.q - tr.record.q_d
        for j in range(2):
            ax[j].plot(tr.record.t, e[:, j], label=n, lw=1)
    for j in range(2):
        ax[j].plot(tr.record.t, tr.record.lower[:, j], "k--", lw=0.8)
        ax[j].plot(tr.record.t, tr.record.upper[:, j], "k--", lw=0.8)
        ax[j].set_ylim(-1.5 * tr.record.upper[:, j].max(), 1.5 * tr.record.upper[:, j].max())
    ax[0].legend(ncol=3, fontsize=7); ax[0].set_title(f"{case}: errors and bounds (Figs. 3/4)")
    plt.show()""",
"""from ncptc_jax.app.compare import markdown_table
from IPython.display import Markdown, display
for case, runs in results.items():
    display(Markdown(f"### {case}\\n" + markdown_table({n: m for n, (_, _, m) in runs.items()})))""",
"""# Parameter estimates (Figs. 5, 6, 8): ||theta_hat|| of the learning controllers
for case, runs in results.items():
    plt.figure(figsize=(8, 3))
    for n, (b, tr, m) in runs.items():
        if b.scenario.controller.learns:
            plt.plot(tr.record.t, np.linalg.norm(tr.record.theta_hat, axis=1), label=n)
    plt.axhline(np.linalg.norm(b.theta), color="k", ls="--", label="||theta||")
    plt.legend(); plt.title(case); plt.show()""",
]),
"02_interval_excitation": ("Interval versus persistent excitation", [
"""H = 1.5 if SHORT else 6.0
steps = cfg("case1_regulation", H)
sines = cfg("case1_regulation", H)
sines["reference"].update(kind="sines", offset=np.array([0.0, 0.0]), freq=np.array([2.0, 3.7]),
                          amp=np.array([[0.3, 0.1], [0.2, 0.2]]), phases=np.array([[0.0, 1.0], [0.5, 2.0]]))
out = {}
for name, c in [("steps (IE)", steps), ("sines (PE)", sines)]:
    c["learning"]["freeze"] = "best"
    b, tr, _ = api.simulate(c)
    out[name] = (b, tr, api.run_metrics(c, b, tr))""",
"""fig, ax = plt.subplots(1, 2, figsize=(11, 3.5))
for name, (b, tr, m) in out.items():
    ax[0].semilogy(tr.record.t, np.maximum(tr.record.lambda_min, 1e-12), label=name)
    err = np.linalg.norm(tr.record.theta_hat - b.theta, axis=1) / np.linalg.norm(b.theta)
    ax[1].semilogy(tr.record.t, err, label=name)
    print(name, "IE time:", m["ie_time"], "lambda_min(final):", m["lambda_min_final"], "T_f bound:", m["Tf_bound"],
          "param error < 5% from", m["param_time_5pct"])
ax[0].set_title("lambda_min of the normalised frozen excitation matrix"); ax[1].set_title("||theta_hat - theta|| / ||theta||")
# freeze = "best" has no T_f bound (the window taken is data dependent): the configured
# T_s + T_c + T_e is drawn for reference only
Tref = float(np.max(steps["nclptc"]["Ts"]) + np.max(steps["nclptc"]["Tc"]) + steps["learning"]["T_e"])
ax[1].axvline(Tref, color="k", ls=":", label="configured T_s + T_c + T_e (no bound with freeze='best')")
for a in ax: a.legend(); a.set_xlabel("t [s]")
plt.show()""",
]),
"03_gain_tuning": ("Gain tuning: the paper's gains against tuned ones", [
"""import copy, tempfile, pathlib
from ncptc_jax.tune.loop import run_tuning
from ncptc_jax.tune import tuner
c = cfg("case1_regulation")
if SHORT:
    c["tuning"].update(iters=3, batch=2, heldout=2, horizon=0.3)
out = pathlib.Path(tempfile.mkdtemp())
res = run_tuning(c, out, progress=False)
print({k: res[k] for k in ["train_initial_cost", "train_final_cost", "heldout_initial_cost", "heldout_final_cost",
                           "heldout_ppb_violations", "rollouts_used"]})
print("black box at equal budget:", res["blackbox"])""",
"""h = res["history"]
fig, ax = plt.subplots(1, 2, figsize=(11, 3.5))
ax[0].plot([x["iter"] for x in h], [x["cost"] for x in h], label="cost (sat, as configured)")
if "surrogate_cost" in h[0]:  # the tuner follows the gradient of the C^1 switch (ncptc_jax/tune/tuner.py)
    ax[0].plot([x["iter"] for x in h], [x["surrogate_cost"] for x in h], "--", label="surrogate (softsat)")
ax[0].axvline(res["selected_iter"], color="k", ls=":", label="selected iterate")
ax[0].legend(); ax[0].set_title("training cost"); ax[0].set_xlabel("iteration")
ax[1].plot([x["iter"] for x in h], [x["omega_margin"] for x in h], label="omega margin")
ax[1].plot([x["iter"] for x in h], [x["iota_margin"] for x in h], label="iota - 1")
ax[1].legend(); ax[1].set_title("constraints (positive at every iterate)")
plt.show()""",
"""# the constraint surface: omega bound over (lam, mu) for k = 5
from ncptc_jax.laws.sliding import omega_bound
mu = np.linspace(0.2, 3, 100); lam_over = np.linspace(1.05, 4, 100)
M, Lr = np.meshgrid(mu, lam_over); Lam = Lr * (1 + M)
plt.contourf(M, Lr, np.log10(np.asarray(omega_bound(5.0, Lam, M))), 30); plt.colorbar(label="log10 omega bound")
plt.xlabel("mu"); plt.ylabel("iota = lam / (1 + mu)"); plt.show()""",
]),
"04_monte_carlo": ("Monte Carlo with vmap: initial conditions and payloads", [
"""import jax, jax.numpy as jnp
from ncptc_jax.app import build
from ncptc_jax.sim import rollout
from ncptc_jax.laws import references
N = 64 if SHORT else 4096
H = 0.5 if SHORT else 3.0
c = cfg("case1_regulation", H); c["run"]["record_every"] = int(round(H / c["run"]["dt"]))
b = build.build(c)
key = jax.random.PRNGKey(0)
k1, k2 = jax.random.split(key)
p = RO.batch_params(b.params, N)
q_d0 = R.derivatives(b.params.ref, jnp.asarray(0.0, b.dtype))[0]
e0 = (b.params.q0 - q_d0) * jax.random.uniform(k1, (N, 2), minval=-0.9, maxval=0.9, dtype=b.dtype)
pay = jax.random.uniform(k2, (N, 1), minval=0.7, maxval=1.3, dtype=b.dtype)
p = p._replace(q0=q_d0 + e0, plant_params=p.plant_params * pay, plant_params_after=p.plant_params * pay)
tr = RO.make_rollout(b.scenario, batched=True)(p)
met = jax.tree_util.tree_map(np.asarray, tr.metrics)
err = np.linalg.norm(np.asarray(tr.theta_hat_final) - np.asarray(p.plant_params), axis=1) / np.linalg.norm(np.asarray(p.plant_params), axis=1)
print(f"{N} runs: violations in {np.mean(met.violations > 0) * 100:.1f}% of them; median final param error {np.median(err):.2e}")""",
"""fig, ax = plt.subplots(1, 3, figsize=(13, 3.2))
ax[0].hist(met.min_margin, 40); ax[0].set_title("smallest bound margin")
ax[1].hist(np.log10(err + 1e-12), 40); ax[1].set_title("log10 final parameter error")
ax[2].hist(np.sqrt(met.ise.sum(1) / H), 40); ax[2].set_title("RMS tracking error [rad]")
plt.show()""",
]),
"05_nlink_mjx": ("n-link arms in MJX: base parameters and convergence", [
"""import jax, jax.numpy as jnp, mujoco
from ncptc_jax.models.arm import load_arm
for name in ["vp6242", "panda"]:
    a = load_arm(name)
    m = mujoco.MjModel.from_xml_string(a.xml); d = mujoco.MjData(m)
    rng = np.random.default_rng(0); worst = 0.0
    for _ in range(3 if SHORT else 20):
        q, qd, acc = (rng.uniform(-3, 3, a.n) for _ in range(3))
        d.qpos[:], d.qvel[:], d.qacc[:] = q, qd, acc; mujoco.mj_inverse(m, d)
        Y = a.regressor(jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qd), jnp.asarray(acc))
        worst = max(worst, float(np.abs(np.asarray(Y) @ a.theta_base - d.qfrc_inverse).max()))
    print(f"{name}: n = {a.n}, standard parameters {a.m_full}, base parameters {a.m}, max |Y theta - mj_inverse| = {worst:.1e}")""",
"""H = 0.05 if SHORT else 4.0
c = cfg("vp6242_tracking", H)
if SHORT:
    c["run"]["record_every"] = 1
b, tr, wall = api.simulate(c)
m = api.run_metrics(c, b, tr)
print({k: m[k] for k in ["ppb_violations", "ppb_min_margin", "param_error_final", "param_time_5pct"]}, f"wall {wall:.0f}s")
e = tr.record.q - tr.record.q_d
plt.figure(figsize=(9, 3)); plt.plot(tr.record.t, e); plt.title("VP-6242 (MJX): joint errors"); plt.show()
err = np.linalg.norm(tr.record.theta_hat - b.theta, axis=1) / np.linalg.norm(b.theta)
plt.figure(figsize=(9, 3)); plt.semilogy(tr.record.t, err); plt.title("base-parameter error"); plt.show()""",
]),
"06_robustness": ("Robustness: the fault matrix on the paper's cases", [
"""import glob
rows = {}
for path in sorted(glob.glob(os.path.join(ROOT, "configs", "faults", "*.toml"))):
    c = config.load(path)
    if SHORT:
        c["run"]["horizon"] = 0.5; c["learning"]["T_e"] = min(c["learning"]["T_e"], 0.5)
    b, tr, _ = api.simulate(c)
    m = api.run_metrics(c, b, tr)
    rows[os.path.basename(path)[:-5]] = m
    print(f"{os.path.basename(path):28s} violations={m['ppb_violations']:5d} first={m['ppb_first_violation']} "
          f"min_margin={m['ppb_min_margin']} param_err={m['param_error_final']} peak_tau={[round(x, 1) for x in m['tau_peak']]}")""",
]),
}

for name, (title, cells) in NB.items():
    nb = nbf.v4.new_notebook()
    nb.cells = [nbf.v4.new_markdown_cell(f"# {title}\n\nSet `NCPTC_SHORT=1` for the short settings used in CI."),
                nbf.v4.new_code_cell(HEAD)] + [nbf.v4.new_code_cell(c) for c in cells]
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nbf.write(nb, f"{name}.ipynb")

"""The front of certified settings: P(violation) (the certificate's 95 % bound) against the
nominal tracking ratio, one point per certificate, and the gains each setting moved.

    python benchmarks/certify_front.py --out FILE.png CERT.json [CERT.json ...]

Each CERT.json is a certificate.json (`ncptc certify ... --reference REF`); one without a
tracking ratio (certified without --reference) is drawn at ratio 1 as a square. The gains are
those of the config each certificate names, built (run from the repository root).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    from matplotlib.figure import Figure

    from ncptc_jax.app.build import build
    from ncptc_jax.app.config import load
    from ncptc_jax.app.io import atomic_savefig

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("certs", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--labels", default=None, help="comma-separated, one per certificate (default: file stems)")
    a = ap.parse_args(argv)
    labels = a.labels.split(",") if a.labels else [p.stem for p in a.certs]
    fig = Figure(figsize=(11, 4.2))
    ax, bx = fig.subplots(1, 2)
    gains = []
    for p, lbl in zip(a.certs, labels):
        c = json.loads(p.read_text())
        r = c.get("tracking_ratio")
        pv = c["violation_probability_upper_95"]
        ax.scatter([r if r is not None else 1.0], [pv], marker="o" if r is not None else "s")
        ax.annotate(f"{lbl}\n{c['violating']}/{c['n']}", (r if r is not None else 1.0, pv), fontsize=7,
                    textcoords="offset points", xytext=(4, 4))
        try:
            cfg = load(c["config"])
            sm = build(cfg, "nclptc").params.gains.smc  # omega as built (the automatic one where 0)
            gains.append((lbl, float(sm.omega[0] * sm.k[0]), float(cfg["nclptc"]["Tc"]), float(sm.mu[0]),
                          float(sm.lam[0])))
        except Exception:  # noqa: BLE001 - a certificate whose config is not at hand here
            gains.append((lbl, None, None, None, None))
    ax.axhline(1e-3, color="k", lw=0.8, ls="--")
    ax.axvline(1.15, color="k", lw=0.8, ls=":")
    ax.set_yscale("log")
    ax.set_xlabel("nominal held-out tracking cost / tracking-only tune's")
    ax.set_ylabel("P(violation) <= (95 %, one-sided)")
    ax.set_title("certified settings (dashed: 1e-3, dotted: ratio 1.15)", fontsize=9)
    names = ["omega k", "T_c", "mu", "lam"]
    for i, (lbl, *vals) in enumerate(gains):
        bx.bar([j + 0.8 * i / max(1, len(gains)) for j in range(4)], [v or 0.0 for v in vals],
               width=0.8 / max(1, len(gains)), label=lbl)
    bx.set_xticks(range(4), names)
    bx.set_yscale("log")
    bx.legend(fontsize=7)
    bx.set_title("the gains each setting holds (omega k as built)", fontsize=9)
    fig.tight_layout()
    atomic_savefig(fig, a.out, dpi=110)
    print(f"-> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

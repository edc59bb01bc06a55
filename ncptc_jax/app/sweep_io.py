"""A sweep's files: the rollouts table (Parquet, pyarrow), its summary (JSON) and its
figures (PNG). Host side; no compilation.

    DIR/sweep.json              what the study is (config, seed, N, chunk, controllers,
                                processes); written first, checked by --resume
    DIR/parts/<controller>-<chunk>-p<process>.parquet
                                one finished chunk's rows of one process, written atomically:
                                the set of finished chunks is the set of these files
    DIR/rollouts.parquet        the table, one row per rollout (one process), or
    DIR/rollouts-<process>.parquet  each process's rows (several processes); read them
                                together as one dataset: pyarrow.dataset.dataset(files),
                                duckdb "SELECT * FROM 'DIR/rollouts*.parquet'",
                                polars.read_parquet("DIR/rollouts*.parquet")
    DIR/summary.json            quantiles of every metric, the violating and diverged counts
                                and the Clopper-Pearson bound, per controller (process 0)
    DIR/figures/*.png           histograms and the worst rollouts against their bounds
                                (standalone matplotlib Figures: no pyplot, no backend switch)

The table's columns (`schema`): controller, index, the inputs (sim/sweep.py: Spec.input_columns),
then the metrics, named as metrics.json names them, per joint j or parameter i with a
suffix: ppb_violations, ppb_first_violation, ppb_min_margin, violation_depth, diverged,
divergence_time, nonfinite_steps, ie_time, rmse_j, iae_j, settle_time_j, tau_peak_j,
param_error_final, param_error_worst_final, param_worst_name, param_error_i (null for a
controller that does not learn); the names are this module's column tuples (SCALAR_METRICS,
JOINT_METRICS, PARAM_SUMMARY_METRICS), and a writer gives exactly them (`to_table`). Every value
that is not finite is null (as in metrics.json); the parameter names are in the file's
metadata (`param_names`) and in summary.json.
"""
from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from ncptc_jax.app.io import atomic_write_bytes, atomic_write_json

INT_COLUMNS = ("index", "ppb_violations", "nonfinite_steps")
STR_COLUMNS = ("controller", "param_worst_name")
BOOL_COLUMNS = ("diverged",)
QUANTILES = (("min", 0.0), ("q01", 0.01), ("q05", 0.05), ("q25", 0.25), ("median", 0.5), ("q75", 0.75),
             ("q95", 0.95), ("q99", 0.99), ("max", 1.0))

# The metric columns, the one list that `schema` (what the table holds) and `to_table`
# (what a writer must give) read: in table order, the rollout's scalars, then NAME_j for
# each joint j and each NAME of JOINT_METRICS, then (learning controllers; null for the
# others) the parameter-error summary and param_error_i for each arm parameter i.
ID_COLUMNS = ("controller", "index")
SCALAR_METRICS = ("ppb_violations", "ppb_first_violation", "ppb_min_margin", "violation_depth", "diverged",
                  "divergence_time", "nonfinite_steps", "ie_time")
JOINT_METRICS = ("rmse", "iae", "settle_time", "tau_peak")
PARAM_SUMMARY_METRICS = ("param_error_final", "param_error_worst_final", "param_worst_name")
PARAM_METRIC = "param_error"


def param_columns(m: int) -> list[str]:
    """The parameter-error columns for m arm parameters (a controller that does not learn
    gives them as None: all null)."""
    return [*PARAM_SUMMARY_METRICS, *(f"{PARAM_METRIC}_{i}" for i in range(m))]


def metric_columns(n: int, m: int) -> list[str]:
    """The metric columns of a table for n joints and m arm parameters, in order."""
    cols = list(SCALAR_METRICS)
    for name in JOINT_METRICS:
        cols += [f"{name}_{j}" for j in range(n)]
    return cols + param_columns(m)


def schema(input_columns, n: int, m: int, param_names=()):
    """The pyarrow schema of a sweep's table (every part file has all of it): ID_COLUMNS,
    the inputs, then metric_columns(n, m)."""
    import pyarrow as pa

    def typ(c):
        if c in INT_COLUMNS:
            return pa.int64()
        if c in STR_COLUMNS:
            return pa.string()
        if c in BOOL_COLUMNS:
            return pa.bool_()
        return pa.float64()

    cols = [*ID_COLUMNS, *input_columns, *metric_columns(n, m)]
    if len(set(cols)) != len(cols):
        dup = sorted({c for c in cols if cols.count(c) > 1})
        raise ValueError(f"sweep table schema: duplicate columns {dup}")
    meta = {b"param_names": json.dumps(list(param_names)).encode()}
    return pa.schema([pa.field(c, typ(c)) for c in cols], metadata=meta)


def to_table(cols: dict, sch):
    """A pyarrow Table of the columns {name: sequence or None} with exactly the names of
    the schema `sch`: None is an all-null column; float values that are not finite are
    null. ValueError naming every schema column that is not given and every given name
    the schema does not have (a misspelt metric is an error, never a null column), or the
    columns whose lengths differ."""
    import pyarrow as pa

    names = list(sch.names)
    missing = [c for c in names if c not in cols]
    unknown = [c for c in cols if c not in set(names)]
    if missing or unknown:
        msg = []
        if missing:
            msg.append(f"missing columns {missing}")
        if unknown:
            msg.append(f"unknown columns {unknown} (not in the schema)")
        raise ValueError("sweep table: " + "; ".join(msg))
    lengths = {c: len(v) for c, v in cols.items() if v is not None}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"sweep table: columns of different lengths {lengths}")
    length = next(iter(lengths.values()), 0)
    arrays = []
    for f in sch:
        v = cols[f.name]
        if v is None:
            arrays.append(pa.nulls(length, f.type))
        elif pa.types.is_floating(f.type):
            a = np.asarray(v, np.float64)
            arrays.append(pa.array(a, f.type, mask=~np.isfinite(a)))
        else:
            arrays.append(pa.array(list(v) if not isinstance(v, np.ndarray) else v, f.type))
    return pa.Table.from_arrays(arrays, schema=sch)


def _parquet_bytes(table) -> bytes:
    import pyarrow.parquet as pq

    buf = io.BytesIO()
    pq.write_table(table, buf)
    return buf.getvalue()


def part_path(out, controller: str, chunk: int, process: int) -> Path:
    return Path(out) / "parts" / f"{controller}-{chunk:06d}-p{process:03d}.parquet"


def write_part(out, controller, chunk, process, table) -> None:
    """One finished chunk's rows, atomically (its presence marks the chunk done)."""
    atomic_write_bytes(part_path(out, controller, chunk, process), _parquet_bytes(table))


def done_chunks(out, controllers, chunks: int, process: int) -> np.ndarray:
    """(len(controllers), chunks) bool: the chunks whose part file of `process` exists
    (temporary files of an interrupted write are ignored)."""
    done = np.zeros((len(controllers), chunks), bool)
    for i, c in enumerate(controllers):
        for k in range(chunks):
            done[i, k] = part_path(out, c, k, process).is_file()
    return done


def clear(out, process: int) -> None:
    """Remove what a sweep in this folder left (a new sweep in an old folder): this
    process's part and table files; process 0 also every process's part and table files
    (an earlier sweep may have had more processes), the summary and the figures."""
    out = Path(out)
    pat = "*.parquet" if process == 0 else f"*-p{process:03d}.parquet"
    for p in (out / "parts").glob(pat):
        p.unlink()
    tables = list(out.glob("rollouts*.parquet")) if process == 0 else [out / f"rollouts-{process}.parquet"]
    for p in tables + ([out / "summary.json"] + list((out / "figures").glob("*.png")) if process == 0 else []):
        p.unlink(missing_ok=True)


def table_path(out, process: int, processes: int) -> Path:
    return Path(out) / ("rollouts.parquet" if processes == 1 else f"rollouts-{process}.parquet")


def write_table(out, controllers, chunks: int, process: int, processes: int, sch) -> Path:
    """Concatenate this process's part files (controllers in order, chunks in order, so
    rows are sorted by controller then index) into its table file, atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    tabs = [pq.read_table(part_path(out, c, k, process), schema=sch) for c in controllers for k in range(chunks)]
    table = pa.concat_tables(tabs) if tabs else sch.empty_table()
    path = table_path(out, process, processes)
    atomic_write_bytes(path, _parquet_bytes(table))
    return path


def table_files(out) -> list[Path]:
    """The table files of a finished sweep (rollouts.parquet or rollouts-<p>.parquet)."""
    out = Path(out)
    one = out / "rollouts.parquet"
    if one.is_file():
        return [one]
    return sorted(out.glob("rollouts-*.parquet"), key=lambda p: int(p.stem.split("-")[1]))


def read_table(out):
    """The whole table of a finished sweep as one pyarrow Table (every process's rows)."""
    import pyarrow.dataset as ds

    files = table_files(out)
    if not files:
        raise FileNotFoundError(f"{out}: no rollouts*.parquet (the sweep has not finished)")
    return ds.dataset([str(f) for f in files], format="parquet").to_table()


def _column(table, name):
    """A float64 numpy column (null -> NaN)."""
    import pyarrow.compute as pc

    col = table.column(name)
    if col.type == "bool":
        col = pc.cast(col, "int64")
    return np.asarray(col.to_numpy(zero_copy_only=False), np.float64)


def quantiles(x) -> dict:
    """{min, q01, ..., max, mean, null}: over the finite values of x; null counts the others."""
    x = np.asarray(x, np.float64)
    f = x[np.isfinite(x)]
    out = {k: (float(np.quantile(f, q)) if f.size else None) for k, q in QUANTILES}
    out["mean"] = float(f.mean()) if f.size else None
    out["null"] = int(x.size - f.size)
    return out


def summary(table, input_columns, n: int, m: int, confidence: float = 0.95) -> dict:
    """Per controller: rollouts, violating (ppb_violations > 0; a non-finite step counts as
    a violation, as in the rollout's metrics), diverged, the violation fraction and its
    one-sided Clopper-Pearson upper bound at `confidence` (sim/sweep.py:
    violation_upper_bound), and the quantiles of every metric column (settle_time_j: null
    where the error never settles, counted under null)."""
    import pyarrow.compute as pc

    from ncptc_jax.sim.sweep import violation_upper_bound

    out = {}
    names = table.column("controller").to_pylist()
    for ctrl in dict.fromkeys(names):
        t = table.filter(pc.equal(table.column("controller"), ctrl))
        N = t.num_rows
        viol = int(np.sum(_column(t, "ppb_violations") > 0))
        div = int(np.sum(_column(t, "diverged") > 0))
        mets = {}
        for c in metric_columns(n, m):
            if c in STR_COLUMNS:
                continue
            mets[c] = quantiles(_column(t, c))
        worst = t.column("param_worst_name").drop_null().to_pylist()
        out[ctrl] = {
            "rollouts": N, "violating": viol, "diverged": div,
            "violation_fraction": viol / N if N else None,
            f"violation_probability_upper_{round(confidence * 100)}": violation_upper_bound(viol, N, confidence),
            "param_worst_counts": {k: worst.count(k) for k in sorted(set(worst))},
            "metrics": mets,
        }
    return out


def write_summary(out, doc: dict) -> None:
    atomic_write_json(Path(out) / "summary.json", doc)


# ----------------------------------------------------------------------------- figures
def sweep_figures(table, n: int, outdir, worst=None, title: str = "") -> list[Path]:
    """Histograms of the smallest margin, the settling time of each joint and the worst
    parameter error (log10), one row per controller; and, where `worst` is given
    ({controller: [(index, t, e (T, n), lower (T, n), upper (T, n)), ...]}), the worst
    rollouts' errors against their bounds. Returns the files written."""
    import pyarrow.compute as pc

    from ncptc_jax.app.figures import save_png, subplots

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    ctrls = list(dict.fromkeys(table.column("controller").to_pylist()))
    files = []
    fig, ax = subplots(len(ctrls), 2 + n, figsize=(3.2 * (2 + n), 2.6 * len(ctrls)), squeeze=False)
    for r, c in enumerate(ctrls):
        t = table.filter(pc.equal(table.column("controller"), c))
        mm = _column(t, "ppb_min_margin")
        a = ax[r, 0]
        a.hist(mm[np.isfinite(mm)], 40)
        a.axvline(0.0, color="k", lw=0.8)
        a.set_title(f"{c}: smallest margin", fontsize=9)
        for j in range(n):
            st = _column(t, f"settle_time_{j}")
            a = ax[r, 1 + j]
            a.hist(st[np.isfinite(st)], 40)
            a.set_title(f"settling time, joint {j} [s] ({int(np.sum(~np.isfinite(st)))} never)", fontsize=9)
        pe = _column(t, "param_error_worst_final")
        a = ax[r, 1 + n]
        if np.isfinite(pe).any():
            a.hist(np.log10(np.maximum(pe[np.isfinite(pe)], 1e-12)), 40)
        a.set_title("log10 worst final parameter error", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=9)
    path = outdir / "histograms.png"
    save_png(fig, path)
    files.append(path)
    if worst:
        for c, runs in worst.items():
            if not runs:
                continue
            fig, ax = subplots(n, 1, figsize=(7, 2.4 * n), sharex=True, squeeze=False)
            for i, (idx, t, e, lo, hi) in enumerate(runs):
                col = f"C{i % 10}"
                for j in range(n):
                    ax[j, 0].plot(t, e[:, j], color=col, lw=1.0, label=f"row {idx}" if j == 0 else None)
                    ax[j, 0].plot(t, lo[:, j], color=col, ls="--", lw=0.6)
                    ax[j, 0].plot(t, hi[:, j], color=col, ls="--", lw=0.6)
            for j in range(n):
                ax[j, 0].set_ylabel(f"e{j + 1} [rad]")
            ax[0, 0].legend(fontsize=7, loc="upper right")
            ax[0, 0].set_title(f"{c}: the {len(runs)} rollouts of smallest margin, errors and bounds (dashed)")
            ax[-1, 0].set_xlabel("t [s]")
            path = outdir / f"worst_{c}.png"
            save_png(fig, path)
            files.append(path)
    return files

"""Atomic result files: write to a temporary file in the same folder, fsync, rename.
A crash never leaves a half-written file under the final name."""
from __future__ import annotations

import io as _io
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np


def atomic_write_bytes(path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_text(path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def jsonable(o):
    """`o` with every non-finite float (Python or numpy scalar, array entry) as None, so
    that the JSON written is strict (no NaN/Infinity tokens) and a diverged run's numbers
    never stop its results from being written. Tuples become lists; other leaves unchanged."""
    if isinstance(o, dict):
        return {k: jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return jsonable(o.tolist())
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def atomic_write_json(path, obj) -> None:
    """Strict JSON, atomically; non-finite floats are written as null (see jsonable)."""
    atomic_write_text(path, json.dumps(jsonable(obj), indent=2, default=_json_default, allow_nan=False) + "\n")


def atomic_savez(path, **arrays) -> None:
    buf = _io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def atomic_savefig(fig, path, **kw) -> None:
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", **kw)
    atomic_write_bytes(path, buf.getvalue())


def to_toml(d: dict) -> str:
    """A config dict (tables of scalars, strings, lists, nested lists) as TOML text."""
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple, np.ndarray)):
            return "[" + ", ".join(val(x) for x in list(v)) + "]"
        if isinstance(v, (float, np.floating)):
            return repr(float(v)) if np.isfinite(v) else ("inf" if v > 0 else "-inf")
        return str(v)
    out = []
    for sec, tab in d.items():
        if not isinstance(tab, dict):
            out.insert(0, f"{sec} = {val(tab)}")
            continue
        out.append(f"[{sec}]")
        for k, v in tab.items():
            out.append(f"{k} = {val(v)}")
        out.append("")
    return "\n".join(out)


class JsonCheckpoint:
    """A resumable run's state in one JSON file, replaced atomically at every save (the
    tuner's `checkpoint` callback: load() -> dict | None, save(dict))."""

    def __init__(self, path):
        self.path = Path(path)

    def load(self):
        return json.loads(self.path.read_text()) if self.path.exists() else None

    def save(self, state: dict) -> None:
        atomic_write_json(self.path, state)

    def clear(self) -> None:
        self.path.unlink(missing_ok=True)


def write_tuning(out, result: dict, title: str = "") -> None:
    """A tune's outputs in the folder `out`: tuned.toml (result['tuned_config']),
    figures/tuning_curves.png, and tuning.json (the rest of the result; written last, so
    that its presence marks a complete run)."""
    from ncptc_jax.app.figures import tuning_curves_figure

    out = Path(out)
    atomic_write_text(out / "tuned.toml", to_toml(result["tuned_config"]))
    tuning_curves_figure(result["curves"], out / "figures" / "tuning_curves.png", title=title)
    atomic_write_json(out / "tuning.json", {k: v for k, v in result.items() if k != "tuned_config"})

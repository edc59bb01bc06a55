"""Atomic result files: write to a temporary file in the same folder, fsync, rename.
A crash never leaves a half-written file under the final name. `to_toml` is the one TOML
writer of the library's configs (tune, excite, compare-tuned; `ncptc init` formats its
values through `toml_data` too). It imports nothing from the library, so every module may
use it."""
from __future__ import annotations

import io as _io
import json
import math
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import tomli_w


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


def toml_data(obj, where: str = "<root>"):
    """`obj` as the plain Python values TOML holds, for a TOML writer: numpy scalars become
    Python scalars, numpy (and other array-like, e.g. jax) arrays and tuples become lists,
    mappings become dicts (keys must be strings), and a mapping entry whose value is None
    is left out. TOML has no null, and a config's absent key takes the loader's default, so
    None stands for "not given": write None only where that default is what is meant (the
    fields a loader fills with None when absent). None inside an array has no such meaning
    and is a ValueError; a value of any other type is a TypeError; both name `where` (the
    dotted path of the value)."""
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise TypeError(f"{where}: a TOML key must be a string, got {type(k).__name__} {k!r}")
            if v is not None:
                out[str(k)] = toml_data(v, k if where == "<root>" else f"{where}.{k}")
        return out
    if isinstance(obj, (list, tuple)):
        out = []
        for i, v in enumerate(obj):
            if v is None:
                raise ValueError(f"{where}[{i}]: TOML has no null; an array cannot hold None")
            out.append(toml_data(v, f"{where}[{i}]"))
        return out
    if isinstance(obj, bool):
        return obj
    if isinstance(obj, np.generic):
        return toml_data(obj.item(), where)
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return float(obj)
    if isinstance(obj, str):
        return str(obj)
    if isinstance(obj, np.ndarray) or hasattr(obj, "__array__"):
        a = np.asarray(obj)
        return toml_data(a.item() if a.ndim == 0 else a.tolist(), where)
    raise TypeError(f"{where}: {type(obj).__name__} {obj!r} has no TOML form")


def to_toml(d: Mapping) -> str:
    """The config dict `d` as TOML text (tomli_w, after `toml_data`): `tomllib.loads` of the
    text gives back `toml_data(d)`: integers as integers, every other float exactly (its
    shortest repr), +/-inf and NaN as TOML's `inf`, `-inf` and `nan`. A nested mapping is a
    table at any depth (`[sweep.gains.nclptc]`, with quoted keys such as `"smc.k"`); each
    table writes its plain keys first, then its sub-tables, each group in the order of
    `d`. A value of None is left out (`toml_data`: the loader's default applies). Strings
    are basic strings with escapes (quotes, backslashes, control characters) and any other
    Unicode as is, so a string must hold no lone surrogate (the text would not encode to
    UTF-8)."""
    return tomli_w.dumps(toml_data(d))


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

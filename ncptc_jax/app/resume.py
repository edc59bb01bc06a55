"""What a resumed run may continue: its key, recorded in its state when the run starts, and
the one comparison every resumable tuning command makes on `--resume` (`ncptc tune`:
tune/loop.py run_tuning; `ncptc compare --tuned`: tune/fair.py compare_tuned).

    key = run_key(cfg, budget, controller="nclptc")          # stored as state["key"]
    check(saved, key, STATE_VERSION, "the checkpoint")       # ConfigError on --resume

A state may be continued only if it is of the reader's state version, records a key, and
every item of the reader's key equals the recorded one; anything else is a
ConfigError("--resume", ...) naming each differing item, never a silent restart or a merge.
"""
from __future__ import annotations

import json

from ncptc_jax.app import sweep as _sweep
from ncptc_jax.app.config import ConfigError

STREAM_FIELDS = ("seed", "distribution", "batch", "heldout")  # tuning.*: the training and held-out batches
COST_SHAPE = ("tail_fraction", "barrier_level")  # tuning.*: the cost's shape, beside its weights tuning.w_*


def run_key(cfg, budget, **items) -> dict:
    """The key of a tuning run of `cfg` with `budget` (FRE or rollouts per method), as JSON
    values:

      library_version   app.sweep.library_version()
      stream_layout     sim.sweep.STREAM_LAYOUT (the rows' random streams)
      config_sha256     app.sweep.config_sha256(cfg): the config as loaded (cfg['_raw']: the
                        file with its base and overrides, a model file by its content), not
                        the changes a command makes to the validated dict in memory (the
                        tuner's setup, compare --tuned's CMA-ES settings); what of those
                        matters is an item of its own
      tuning.seed, tuning.distribution, tuning.batch, tuning.heldout   the batches' streams
      budget            float(budget)
      tuning.w_*, tuning.tail_fraction, tuning.barrier_level   the cost
      **items           the command's own (controller, ...)
    """
    tc = cfg["tuning"]
    from ncptc_jax.sim.sweep import STREAM_LAYOUT

    key = {"library_version": _sweep.library_version(), "config_sha256": _sweep.config_sha256(cfg),
           "stream_layout": STREAM_LAYOUT}
    key.update({f"tuning.{k}": tc[k] for k in STREAM_FIELDS})
    key["budget"] = float(budget)
    key.update({f"tuning.{k}": float(tc[k]) for k in sorted(tc) if k.startswith("w_") or k in COST_SHAPE})
    key.update(items)
    return json.loads(json.dumps(key))  # as a JSON state holds it (tuples as lists)


def _fmt(v) -> str:
    return json.dumps(v) if not isinstance(v, str) else repr(v)


def check(saved: dict | None, key: dict, version: int, where: str, notes: dict | None = None) -> None:
    """Whether the state `saved` (None: nothing to continue, accepted) may be continued by a
    run with `key` that writes state version `version`: ConfigError('--resume') unless
    saved['version'] == version, saved records a key, and saved['key'][item] == key[item]
    for every item of `key` (each differing item named, with notes[item] where given).
    `where` names the state in the message ('the checkpoint', a file)."""
    if saved is None:
        return
    how = "resume with the config, flags and library the run started with, or start afresh without --resume"
    if saved.get("version") != version:
        raise ConfigError("--resume", f"state_version = {version} differs from {where}'s {_fmt(saved.get('version'))}: "
                          f"a state of another layout cannot be continued; start afresh without --resume")
    old = saved.get("key")
    if not isinstance(old, dict):
        raise ConfigError("--resume", f"{where} records no resume key (written by an older library): it cannot be "
                          "continued; start afresh without --resume")
    diffs = []
    for item, new in key.items():
        if item not in old or old[item] != new:
            note = (notes or {}).get(item)
            diffs.append(f"{item} = {_fmt(new)} differs from {where}'s "
                         f"{_fmt(old[item]) if item in old else '(none)'}" + (f" ({note})" if note else ""))
    if diffs:
        raise ConfigError("--resume", "; ".join(diffs) + f": {how}")

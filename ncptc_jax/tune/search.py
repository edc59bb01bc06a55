"""Search methods of the tuner, each a resumable state machine over a `Problem`.

    state = method.init(problem)            # a JSON-able dict
    while not method.done(state):
        state = method.step(problem, state)  # one unit of work: a chunk, a generation, an iteration

Every method starts from the configured gains u0 as its incumbent (their training cost is
known to all and charged to none) and keeps the candidate with the lowest *training* cost
of the controller as configured (`best_u`, `best_train`): the held-out batch never
selects. Every evaluation is charged to the method's budget in forward-rollout
equivalents (FRE): a training cost of one candidate costs B (the batch size), a gradient
of one start B x `Problem.grad_fre`, the measured time of a gradient over the time of a
forward rollout of the same batch (loop.calibrate). A method never starts a unit of work
its remaining budget cannot pay for.

Methods:
  * GradientSearch ('gradient'): a screening phase (scrambled Sobol points in a box of
    half-width `radius` around u0, in the tuning map's log coordinates: each gain's excess
    over its floor times e^{+-radius}), then adam (optax) from the best `starts` screened
    points at once (one vmapped gradient program), keeping the better half every `rung`
    iterations (successive halving) down to one, with a cosine schedule over the
    iterations the budget pays for. Gradients are those of the surrogate controller
    (tuner.surrogate; with Problem.stages > 1 a continuation of surrogates, each taking an
    equal share of a descent's iterations in order, `GradientSearch.stage`); the training
    cost of each iterate is the configured controller's.
    With `patience` P > 0, a descent down to one start that has not lowered its own best
    training cost by a relative 1e-3 over P evaluated iterates of its last surrogate stage
    has stalled: it ends, and a new descent (a fresh schedule over the remaining budget)
    starts from the best start (u0 or a screened point) of finite training cost that no
    descent has started from (multi-start local search; none left: it goes on). A
    non-finite iterate counts as a stalled one.
  * RandomSearch ('random'): u0 + sigma N(0, I).
  * CMAES ('cma_es'): evosax's CMA-ES from u0 with step size sigma and its default
    population 4 + floor(3 ln p).
"""
from __future__ import annotations

import functools
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ncptc_jax.models.numbers import finite_or_none


def _inf(x):
    return math.inf if x is None else float(x)


class Problem:
    """What a search method may call, and what each call costs.

    flat0: (p,) u0 as a flat vector; unravel: flat -> u pytree; batch: B;
    train_cost(X (k, p)) -> (k,) training costs of the controller as configured;
    grad(X (k, p)) -> ((k,) surrogate costs, (k, p) gradients), or with stages > 1
    grad(X, stage) for stage in [0, stages), the surrogate of that stage (a continuation:
    GradientSearch gives each stage an equal share of a descent's iterations, in order);
    grad_fre: FRE of one start's gradient per batch member (the same at every stage); c0:
    the training cost of u0; seed: of every method's randomness; dtype: the run's
    (optimiser states are kept in it)."""

    def __init__(self, flat0, unravel, batch: int, train_cost: Callable, grad: Callable, grad_fre: float, c0: float,
                 seed: int, dtype=jnp.float32, stages: int = 1):
        self.flat0 = np.asarray(flat0, np.float64)
        self.unravel = unravel
        self.batch = batch
        self.train_cost = train_cost
        self.grad = grad
        self.grad_fre = float(grad_fre)
        self.c0 = float(c0)
        self.seed = int(seed)
        self.dtype = dtype
        self.stages = max(1, int(stages))

    def gradient(self, X, stage: int = 0):
        """grad at a stage (the only one when stages == 1)."""
        return self.grad(X) if self.stages == 1 else self.grad(X, stage)

    @property
    def p(self) -> int:
        return int(self.flat0.size)


def _base_state(prob: Problem, budget: float) -> dict:
    return {"budget": float(budget), "spent": 0.0, "wall_s": 0.0, "rollouts": 0, "best_u": prob.flat0.tolist(),
            "best_train": finite_or_none(prob.c0), "improved": True, "curve": []}


def _offer(st: dict, X, costs) -> None:
    """Keep the lowest finite training cost seen (strictly lower than the incumbent)."""
    for x, c in zip(np.asarray(X), np.asarray(costs, np.float64)):
        if np.isfinite(c) and c < _inf(st["best_train"]):
            st["best_u"], st["best_train"], st["improved"] = np.asarray(x, np.float64).tolist(), float(c), True


def _charge(st: dict, fre: float, rollouts: int) -> None:
    st["spent"] += float(fre)
    st["rollouts"] += int(rollouts)


class RandomSearch:
    name = "random"

    def __init__(self, budget: float, sigma: float, chunk: int = 1):
        self.budget, self.sigma, self.chunk = float(budget), float(sigma), int(chunk)

    def init(self, prob: Problem) -> dict:
        st = _base_state(prob, self.budget)
        st.update(n=int(self.budget // prob.batch), done=0)
        return st

    def done(self, st) -> bool:
        return st["done"] >= st["n"]

    def candidates(self, prob: Problem, lo: int, hi: int):
        """Candidates lo..hi-1: each drawn from its own key (seed + 7, index), so a chunk's
        candidates do not depend on the chunk size."""
        base = jax.random.PRNGKey(prob.seed + 7)
        z = np.stack([np.asarray(jax.random.normal(jax.random.fold_in(base, i), (prob.p,)), np.float64)
                      for i in range(lo, hi)])
        return prob.flat0[None] + self.sigma * z

    def step(self, prob: Problem, st: dict) -> dict:
        lo = st["done"]
        hi = min(st["n"], lo + self.chunk)
        X = self.candidates(prob, lo, hi)
        _offer(st, X, prob.train_cost(X))
        _charge(st, (hi - lo) * prob.batch, (hi - lo) * prob.batch)
        st["done"] = hi
        return st


@functools.lru_cache(maxsize=32)
def _cma(p: int, pop: int, sigma: float):
    """evosax's CMA-ES for p variables (float32), its parameters, jitted ask and tell, and
    the tree structure of its state (one per shape, so a search never retraces)."""
    from evosax.algorithms import CMA_ES

    es = CMA_ES(population_size=pop, solution=jnp.zeros((p,), jnp.float32))
    params = es.default_params.replace(std_init=sigma)
    ref, treedef = jax.tree_util.tree_flatten(es.init(jax.random.PRNGKey(0), jnp.zeros((p,), jnp.float32), params))
    return es, params, jax.jit(es.ask), jax.jit(es.tell), treedef, [r.dtype for r in ref]


class CMAES:
    name = "cma_es"

    def __init__(self, budget: float, sigma: float, population: int | None = None):
        self.budget, self.sigma, self.population = float(budget), float(sigma), population

    def _pop(self, prob: Problem) -> int:
        return self.population or 4 + int(3 * np.log(prob.p))

    def init(self, prob: Problem) -> dict:
        pop = self._pop(prob)
        es, params, _, _, _, _ = _cma(prob.p, pop, self.sigma)
        st = _base_state(prob, self.budget)
        state = es.init(jax.random.PRNGKey(prob.seed + 11), jnp.asarray(prob.flat0, jnp.float32), params)
        st.update(pop=pop, gens=int(self.budget // (pop * prob.batch)), gen=0,
                  es_state=[np.asarray(x).tolist() for x in jax.tree_util.tree_leaves(state)])
        return st

    def done(self, st) -> bool:
        return st["gen"] >= st["gens"]

    def step(self, prob: Problem, st: dict) -> dict:
        pop = st["pop"]
        _, params, ask, tell, treedef, dtypes = _cma(prob.p, pop, self.sigma)
        state = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x, dtype=d) for x, d in zip(st["es_state"], dtypes)])
        ka, kt = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(prob.seed + 11), st["gen"]))
        X, state = ask(ka, state, params)
        cs = np.asarray(prob.train_cost(np.asarray(X, np.float64)), np.float64)
        _offer(st, np.asarray(X, np.float64), cs)
        ok = np.isfinite(cs)
        fill = (cs[ok].max() + 1.0) if ok.any() else 1e30  # a diverged candidate ranks last
        state, _ = tell(kt, X, jnp.asarray(np.where(ok, cs, fill), jnp.float32), state, params)
        st["es_state"] = [np.asarray(x).tolist() for x in jax.tree_util.tree_leaves(state)]
        _charge(st, pop * prob.batch, pop * prob.batch)
        st["gen"] += 1
        return st


class _Adam(NamedTuple):
    vinit: Callable    # (M, p) -> the M starts' optimiser states
    vupdate: Callable  # (grads (M, p), states, params (M, p)) -> (updates (M, p), states)


@functools.lru_cache(maxsize=32)
def _adam(lr: float, T: int, lr_floor: float, clip: float) -> _Adam:
    """optax: adam with a cosine schedule over T steps (down to lr_floor x lr) after
    clipping the gradient's norm; a start whose cost or gradient is not finite (a diverged
    rollout) skips its step. Vmapped over starts and jitted, once per schedule."""
    sched = optax.cosine_decay_schedule(lr, T, alpha=lr_floor)
    opt = optax.apply_if_finite(optax.chain(optax.clip_by_global_norm(clip), optax.adam(sched)), 10**9)
    return _Adam(jax.jit(jax.vmap(opt.init)), jax.jit(jax.vmap(opt.update)))


def sobol_box(p: int, n: int, seed: int) -> np.ndarray:
    """(n, p) scrambled Sobol points in [-1, 1]^p (scipy.stats.qmc, deterministic in seed)."""
    if n <= 0:
        return np.zeros((0, p))
    from scipy.stats import qmc

    m = int(math.ceil(math.log2(max(n, 1))))
    pts = qmc.Sobol(p, scramble=True, seed=seed).random_base2(m)[:n]
    return 2.0 * pts - 1.0


class GradientSearch:
    name = "gradient"

    def __init__(self, budget: float, lr: float, clip: float, screen: int = 16, radius: float = 2.0,
                 starts: int = 1, rung: int = 4, chunk: int = 1, lr_floor: float = 0.1, eval_every: int = 1,
                 patience: int = 0):
        self.budget, self.lr, self.clip = float(budget), float(lr), float(clip)
        self.screen, self.radius, self.starts, self.rung = int(screen), float(radius), int(starts), int(rung)
        self.chunk, self.lr_floor, self.eval_every = max(1, int(chunk)), float(lr_floor), max(1, int(eval_every))
        self.patience = max(0, int(patience))

    # ------------------------------------------------------------------ the schedule
    def _iter_cost(self, prob: Problem, M: int, evaluate: bool = True) -> float:
        """FRE of one descent iteration with M starts: their gradients and, on an
        evaluating iteration, the training costs of their new iterates."""
        return M * prob.batch * (prob.grad_fre + (1.0 if evaluate else 0.0))

    def plan(self, prob: Problem, remaining: float, starts: int | None = None) -> list[int]:
        """The number of starts at each descent iteration that `remaining` FRE pays for:
        `starts` (default self.starts) for `rung` iterations, then half (rounded up), ...
        down to 1. Every `eval_every`-th iteration, every halving point and the last
        iteration evaluate their iterates' training costs (`_evaluates`)."""
        out, M, spent = [], max(1, self.starts if starts is None else int(starts)), 0.0
        while spent + self._iter_cost(prob, M, False) <= remaining + 1e-9:  # a gradient at least
            out.append(M)
            spent += self._iter_cost(prob, M, False)
            if M > 1 and len(out) % self.rung == 0:
                M = (M + 1) // 2
        while out and self.schedule_cost(prob, out) > remaining + 1e-9:
            out.pop()
        return out

    def schedule_cost(self, prob: Problem, sched) -> float:
        """FRE of a descent schedule (gradients and the evaluations `_evaluates` asks for)."""
        return sum(self._iter_cost(prob, M, self._evaluates(sched, i)) for i, M in enumerate(sched))

    def _evaluates(self, sched, i: int) -> bool:
        """Whether descent iteration i (0-based) of the schedule evaluates its iterates."""
        k = i + 1
        return (k == len(sched) or k % self.eval_every == 0
                or (i + 1 < len(sched) and sched[i + 1] < sched[i]))

    def _optimizer(self, T: int):
        return _adam(self.lr, max(T, 1), self.lr_floor, self.clip)

    # ------------------------------------------------------------------ state machine
    def init(self, prob: Problem) -> dict:
        st = _base_state(prob, self.budget)
        n = min(self.screen, int(self.budget // prob.batch))
        X = prob.flat0[None] + self.radius * sobol_box(prob.p, n, prob.seed + 13)
        st.update(phase="screen" if n else "plan", screen_X=X.tolist(), screen_c=[], it=0)
        return st

    def done(self, st) -> bool:
        return st["phase"] == "done"

    def step(self, prob: Problem, st: dict) -> dict:
        if st["phase"] == "screen":
            X = np.asarray(st["screen_X"], np.float64)
            lo = len(st["screen_c"])
            hi = min(len(X), lo + self.chunk)
            cs = np.asarray(prob.train_cost(X[lo:hi]), np.float64)
            _offer(st, X[lo:hi], cs)
            st["screen_c"] += [finite_or_none(c) for c in cs]
            _charge(st, (hi - lo) * prob.batch, (hi - lo) * prob.batch)
            if hi >= len(X):
                st["phase"] = "plan"
            return st
        if st["phase"] == "plan":
            return self._start_descent(prob, st)
        return self._descend(prob, st)

    @staticmethod
    def _free_starts(prob: Problem, st: dict) -> list[int]:
        """Indices into [u0, screened points] a descent may start from, best training cost
        first: none twice, and a restart only from a point of finite cost."""
        c = np.asarray([_inf(prob.c0)] + [_inf(x) for x in st["screen_c"]])
        used = set(st.get("used", []))
        return [int(i) for i in np.argsort(c, kind="stable") if int(i) not in used and (not used or np.isfinite(c[i]))]

    def _start_descent(self, prob: Problem, st: dict) -> dict:
        X = np.concatenate([prob.flat0[None], np.asarray(st["screen_X"], np.float64).reshape(-1, prob.p)])
        c = np.asarray([_inf(prob.c0)] + [_inf(x) for x in st["screen_c"]])
        used = set(st.get("used", []))
        free = self._free_starts(prob, st)
        sched = self.plan(prob, st["budget"] - st["spent"], min(max(1, self.starts), max(1, len(free))))
        if not sched or not free:
            st["phase"] = "done"
            return st
        order = np.asarray(free[: sched[0]], int)
        U = X[order]
        opt = self._optimizer(len(sched))
        os_ = opt.vinit(jnp.asarray(U, prob.dtype))
        st.update(phase="descend", schedule=sched, U=U.tolist(), start_ids=order.tolist(),
                  opt=[np.asarray(x).tolist() for x in jax.tree_util.tree_leaves(os_)],
                  last_c=[finite_or_none(x) for x in c[order]], it=0, used=sorted(used | {int(i) for i in order}),
                  descents=st.get("descents", 0) + 1, desc_best=finite_or_none(np.min(c[order])), stall=0)
        return st

    @staticmethod
    def stage(prob: Problem, it: int, T: int) -> int:
        """The surrogate stage of iteration it of a T-iteration descent: equal shares in
        order, the later stages taking the remainder, so that the last iteration is always
        in the last stage."""
        return prob.stages - 1 - (T - 1 - it) * prob.stages // T

    def _stalled(self, st: dict, cs) -> bool:
        """Whether the descent (down to one start) has gone `patience` evaluated iterates
        without lowering its best training cost by a relative 1e-3 (updates the count)."""
        if not self.patience or len(st["U"]) > 1:
            return False
        c, best = float(np.min(np.asarray([_inf(x) for x in cs]))), _inf(st.get("desc_best"))
        if math.isfinite(c) and (not math.isfinite(best) or c < best - 1e-3 * abs(best)):
            st["desc_best"], st["stall"] = c, 0
            return False
        st["stall"] = st.get("stall", 0) + 1
        return st["stall"] >= self.patience

    def _opt_state(self, prob: Problem, opt, M: int, leaves):
        ref, treedef = jax.tree_util.tree_flatten(opt.vinit(jnp.zeros((M, prob.p), prob.dtype)))
        return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x, dtype=r.dtype) for x, r in zip(leaves, ref)])

    def _descend(self, prob: Problem, st: dict) -> dict:
        sched, it = st["schedule"], st["it"]
        U = np.asarray(st["U"], np.float64)
        M = U.shape[0]
        if M > sched[it]:  # successive halving: keep the better half by their latest training cost
            keep = np.argsort(np.asarray([_inf(x) for x in st["last_c"]]), kind="stable")[: sched[it]]
            U = U[keep]
            st["start_ids"] = [st["start_ids"][i] for i in keep]
            st["opt"] = [np.asarray(x)[keep].tolist() for x in st["opt"]]
            M = U.shape[0]
        opt = self._optimizer(len(sched))
        os_ = self._opt_state(prob, opt, M, st["opt"])
        stage = self.stage(prob, it, len(sched))
        V, G = prob.gradient(U, stage)
        upd, os_ = opt.vupdate(jnp.asarray(G, prob.dtype), os_, jnp.asarray(U, prob.dtype))
        U = U + np.asarray(upd, np.float64)
        evaluate = self._evaluates(sched, it)
        row = {"it": it, "descent": st.get("descents", 1), "starts": st["start_ids"],
               "surrogate": [finite_or_none(v) for v in V]}
        if prob.stages > 1:
            row["stage"] = stage
        if evaluate:  # the new iterates' training costs (the controller as configured)
            cs = np.asarray(prob.train_cost(U), np.float64)
            _offer(st, U, cs)
            st["last_c"] = [finite_or_none(c) for c in cs]
            row["train_after"] = st["last_c"]
        st.setdefault("trace", []).append(row)
        _charge(st, self._iter_cost(prob, M, evaluate), M * prob.batch * (2 if evaluate else 1))
        st.update(U=U.tolist(), opt=[np.asarray(x).tolist() for x in jax.tree_util.tree_leaves(os_)], it=it + 1)
        if st["it"] >= len(sched):
            st["phase"] = "done"
        elif evaluate and stage == prob.stages - 1 and self._stalled(st, st["last_c"]):
            if self._free_starts(prob, st):
                row["restart"] = True
                st["phase"] = "plan"  # a new descent from the best unused start
        return st

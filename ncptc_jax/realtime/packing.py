"""The real-time step's state layout: every buffer small, so that XLA:CPU runs the step on
the calling thread.

Why: XLA:CPU runs a program whose buffers are all at most SMALL_BUFFER_BYTES (512 bytes)
sequentially on the calling thread; a program with a larger buffer has its independent
operations handed to the runtime's intra-op thread pool. A learning controller's step is
many small operations that become ready together (the excitation window's, the filters',
the per-joint laws'), and for such a step the hand-off costs more than the operations.
So where it can (small arms), the real-time wrapper keeps every buffer of its compiled
step small:

* the excitation ring (learning.ExcitationState.blocks_T (K, m, m), blocks_N (K, m)) is
  held as K separate blocks, a SplitRing, when one block has at most SMALL_BUFFER values
  (`_split_rings`); this module registers SplitRing's implementations of the two ring
  operations (learning.ring_write, learning.ring_sum_but), which give the stacked
  layout's numbers bit for bit;
* the whole controller state is packed into vectors of at most 512 bytes (StatePacker).

Where some array is over the limit whatever the layout (the n-link arms' matrices) the
ring stays stacked and the state is one vector. Check a compiled step with
`TF_CPP_VMODULE=thunk_executor=2` (it logs `is_sequential=...`).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.laws import learning

SMALL_BUFFER_BYTES = 512  # XLA:CPU's limit for sequential execution
SMALL_BUFFER = 128  # values of float32 in SMALL_BUFFER_BYTES (64 of float64)


def small_values(dtype) -> int:
    """Values of `dtype` in SMALL_BUFFER_BYTES."""
    return SMALL_BUFFER_BYTES // np.dtype(dtype).itemsize


@jax.tree_util.register_pytree_node_class
class SplitRing(tuple):
    """An excitation ring held as K separate blocks: SplitRing((b_0, ..., b_{K-1})), every
    block of one shape ((m, m) for blocks_T, (m,) for blocks_N); slot k is b_k, as slot k of
    the stacked (K, ...) array. A pytree whose K leaves are the blocks; len() is K."""

    __slots__ = ()

    def tree_flatten(self):
        return tuple(self), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(children)

    @classmethod
    def from_stacked(cls, blocks) -> "SplitRing":
        """The (K, ...) stacked ring as K blocks."""
        return cls(blocks[k] for k in range(blocks.shape[0]))

    def stacked(self):
        """The (K, ...) stacked array of the same blocks."""
        return jnp.stack(tuple(self))


@learning.ring_write.register(SplitRing)
def _split_ring_write(blocks, idx, wrap, new):
    return SplitRing(jnp.where(wrap & (idx == k), new, b) for k, b in enumerate(blocks))


@learning.ring_sum_but.register(SplitRing)
def _split_ring_sum_but(blocks, idx):
    # the stacked form's arithmetic: the K blocks added in slot order, then slot idx subtracted
    total, pick = blocks[0], blocks[0]
    for k in range(1, len(blocks)):
        total = total + blocks[k]
        pick = jnp.where(idx == k, blocks[k], pick)
    return total - pick


def _is_excitation(x) -> bool:
    return isinstance(x, learning.ExcitationState)


def _split_rings(state, limit: int = SMALL_BUFFER):
    """The controller state with every excitation ring of small blocks (m * m <= limit
    values) held as a SplitRing; other rings and every other leaf unchanged. The same
    numbers; a ring already split stays as it is."""

    def f(x):
        if _is_excitation(x) and x.cur_T.size <= limit and not isinstance(x.blocks_T, SplitRing):
            return x._replace(blocks_T=SplitRing.from_stacked(x.blocks_T), blocks_N=SplitRing.from_stacked(x.blocks_N))
        return x

    return jax.tree_util.tree_map(f, state, is_leaf=_is_excitation)


def _stack_rings(state):
    """The inverse of _split_rings: every SplitRing of the state stacked again."""

    def f(x):
        if _is_excitation(x) and isinstance(x.blocks_T, SplitRing):
            return x._replace(blocks_T=x.blocks_T.stacked(), blocks_N=x.blocks_N.stacked())
        return x

    return jax.tree_util.tree_map(f, state, is_leaf=_is_excitation)


def small_layout(st0, dtype):
    """The layout the real-time step holds a state of this controller in: `_split_rings`
    (at `dtype`'s small-buffer limit) where that makes every array of the state small
    enough for StatePacker to pack it into small vectors, else the identity (the ring
    stacked, the state one vector). st0: a state in the library's layout. Returns a
    function of a state in the library's layout."""
    lim = small_values(dtype)
    if StatePacker(_split_rings(st0, lim), dtype).small:
        return lambda st: _split_rings(st, lim)
    return lambda st: st


class StatePacker:
    """A controller state as a tuple of vectors of one dtype, and back.

    st0: a state (any pytree of arrays) fixing the tree structure, shapes and dtypes;
    dtype: the vectors' dtype; chunk: the most values of one vector (default
    small_values(dtype), 512 bytes; 0: one vector).

    When every array of the state has at most `chunk` values (`small` is then True), they
    are packed into vectors of at most `chunk` values (first fit, largest first), so that
    no buffer of the compiled step exceeds SMALL_BUFFER_BYTES and XLA:CPU runs it on the
    calling thread (module docstring). Otherwise one vector of the whole state, in leaf
    order (as jax.flatten_util.ravel_pytree). unpack(pack(state)) gives the state back,
    each leaf in its own dtype and shape (exact where `dtype` holds the leaves' values)."""

    def __init__(self, st0, dtype, chunk: int | None = None):
        chunk = small_values(dtype) if chunk is None else chunk
        leaves, self.treedef = jax.tree_util.tree_flatten(st0)
        self.shapes = [np.shape(x) for x in leaves]
        self.dtypes = [jnp.asarray(x).dtype for x in leaves]
        self.dtype = dtype
        sizes = [int(np.prod(sh)) for sh in self.shapes]
        if chunk and sizes and max(sizes) <= chunk:
            bins, loads = [], []
            for i in sorted(range(len(sizes)), key=lambda i: -sizes[i]):
                for b in range(len(bins)):
                    if loads[b] + sizes[i] <= chunk:
                        bins[b].append(i)
                        loads[b] += sizes[i]
                        break
                else:
                    bins.append([i])
                    loads.append(sizes[i])
            self.bins = bins
        else:
            self.bins = [list(range(len(leaves)))]
        self.small = bool(chunk) and bool(sizes) and max(sizes) <= chunk
        self.sizes = sizes

    def pack(self, state):
        """The state (the structure of st0) as a tuple of 1-D vectors of `dtype`."""
        leaves = jax.tree_util.tree_leaves(state)
        return tuple(jnp.concatenate([jnp.ravel(leaves[i]).astype(self.dtype) for i in b] or
                                     [jnp.zeros((0,), self.dtype)]) for b in self.bins)

    def unpack(self, chunks):
        """The state of a tuple of vectors made by `pack`."""
        leaves = [None] * len(self.shapes)
        for c, b in zip(chunks, self.bins):
            o = 0
            for i in b:
                leaves[i] = c[o:o + self.sizes[i]].reshape(self.shapes[i]).astype(self.dtypes[i])
                o += self.sizes[i]
        return jax.tree_util.tree_unflatten(self.treedef, leaves)

"""The deadline account of a real-time loop in fixed memory: LatencyStats.

    acc = LatencyStats(deadline_s=1e-3, window=2**16, trace=0)
    acc.record(seconds)        # each period: O(1), no allocation that outlives the call
    acc.summary()              # count, misses, max, mean over the whole run; p50 / p99 / p99.9
                               # over the window
    acc.window_us()            # the window's latencies in time order [us]

Every buffer is allocated, and its pages written once, when the object is made (a page
fault inside a period is a latency spike); `reset` clears the account without
reallocating. Memory is fixed by `window` and `trace`, whatever the number of periods: a
loop at 1 kHz records 3.6 million periods an hour into the same 8 (window + trace) bytes.

Two kinds of figures:

* streaming totals over every period since the last reset: count, misses (latency >
  deadline), max, mean (a running sum);
* exact order statistics over the window, the last `window` periods (all of them while
  count <= window): p50, p99, p99.9 as numpy.percentile's (linear interpolation) of the
  window's values, and the window's own misses, max and mean.

The optional trace (trace = K > 0, off by default) keeps the last K latencies as well, for
export (a plot, a file) at a length other than the window's.
"""
from __future__ import annotations

import numpy as np

DEFAULT_WINDOW = 2 ** 16  # periods: 65.5 s at 1 kHz, 512 KiB


def _prefaulted(size: int) -> np.ndarray:
    """(size,) float64 zeros with every page written (np.zeros maps pages on first write)."""
    a = np.empty(size)
    a.fill(0.0)
    return a


class _Ring:
    """The last `cap` values of a stream in a preallocated (cap,) float64 array."""

    __slots__ = ("buf", "cap", "pos", "count")

    def __init__(self, cap: int):
        self.buf = _prefaulted(cap)
        self.cap = cap
        self.pos = 0  # where the next value goes
        self.count = 0  # values written since the last reset

    def push(self, x: float):
        p = self.pos
        self.buf[p] = x
        p += 1
        self.pos = 0 if p == self.cap else p
        self.count += 1

    def reset(self):
        self.pos = 0
        self.count = 0

    def values(self) -> np.ndarray:
        """The held values (at most cap) in the order they came, oldest first (a new array)."""
        if self.count < self.cap:
            return self.buf[:self.count].copy()
        return np.concatenate([self.buf[self.pos:], self.buf[:self.pos]])

    def unordered(self) -> np.ndarray:
        """A view of the held values in storage order (for order-free statistics)."""
        return self.buf[:min(self.count, self.cap)]


class LatencyStats:
    """Latencies [s] of a periodic loop against a deadline [s], in fixed memory (module
    docstring). window: the number of last periods the order statistics are exact over
    (>= 1); trace: K > 0 keeps the last K latencies as well (0: off)."""

    def __init__(self, deadline_s: float, window: int = DEFAULT_WINDOW, trace: int = 0):
        window, trace = int(window), int(trace)
        if window < 1:
            raise ValueError(f"window = {window!r}: must be an integer >= 1 [periods]")
        if trace < 0:
            raise ValueError(f"trace = {trace!r}: must be an integer >= 0 [periods] (0: off)")
        self.deadline_s = float(deadline_s)
        self.window = window
        self.trace_len = trace
        self._ring = _Ring(window)
        self._trace = _Ring(trace) if trace else None
        self.reset()

    def reset(self):
        """Forget every period (the buffers stay allocated)."""
        self._ring.reset()
        if self._trace is not None:
            self._trace.reset()
        self.count = 0
        self.misses = 0
        self.max_s = 0.0
        self.sum_s = 0.0

    def record(self, s: float):
        """Account one period's latency s [s]: O(1), writes into the preallocated buffers."""
        r = self._ring
        p = r.pos
        r.buf[p] = s
        p += 1
        r.pos = 0 if p == r.cap else p
        r.count += 1
        if self._trace is not None:
            self._trace.push(s)
        self.count += 1
        self.sum_s += s
        if s > self.max_s:
            self.max_s = s
        if s > self.deadline_s:
            self.misses += 1

    @property
    def nbytes(self) -> int:
        """Bytes held by the buffers (fixed at construction)."""
        return self._ring.buf.nbytes + (self._trace.buf.nbytes if self._trace is not None else 0)

    def window_us(self) -> np.ndarray:
        """(min(count, window),) the window's latencies in time order, oldest first [us]."""
        return self._ring.values() * 1e6

    def trace_us(self) -> np.ndarray | None:
        """(min(count, trace),) the trace's latencies in time order [us]; None when off."""
        return None if self._trace is None else self._trace.values() * 1e6

    def percentiles_us(self, qs) -> np.ndarray:
        """numpy.percentile of the window's latencies at the percents qs [us] (count >= 1)."""
        return np.percentile(self._ring.unordered(), qs) * 1e6

    def summary(self) -> dict:
        """{"count": 0} before the first period; else the totals (count, misses,
        miss_fraction, max_us, mean_us, deadline_us) and the window's figures (window,
        window_count, window_misses, window_max_us, window_mean_us, p50_us, p99_us,
        p999_us)."""
        if self.count == 0:
            return {"count": 0}
        w = self._ring.unordered()
        p50, p99, p999 = np.percentile(w, [50, 99, 99.9]) * 1e6
        return {"count": int(self.count), "misses": int(self.misses), "miss_fraction": self.misses / self.count,
                "max_us": self.max_s * 1e6, "mean_us": self.sum_s / self.count * 1e6,
                "deadline_us": self.deadline_s * 1e6, "window": self.window, "window_count": int(w.size),
                "window_misses": int(np.count_nonzero(w > self.deadline_s)),
                "window_max_us": float(w.max()) * 1e6, "window_mean_us": float(w.mean()) * 1e6,
                "p50_us": float(p50), "p99_us": float(p99), "p999_us": float(p999)}

"""Plain-number helpers that every floor may import (models is the lowest floor; this
module imports nothing from the library)."""
from __future__ import annotations

import math


def finite_or_none(x) -> float | None:
    """`x` as a Python float, or None where it is not finite (NaN, +/-inf): the value a
    result file records for a diverged or undefined number (JSON has no NaN)."""
    x = float(x)
    return x if math.isfinite(x) else None

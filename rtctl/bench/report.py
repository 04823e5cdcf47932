"""Benchmark reporting: percentiles, a printed table and a JSON file.

Benchmarks print what they measured, never a constant; this module only
formats.  Percentiles use numpy's default (linear) interpolation.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np


def summarize(samples: Iterable[float], percentiles: Sequence[float] = (50, 99)) -> dict[str, float]:
    """Return {"p50": .., "p99": .., "max": .., "mean": .., "n": ..} of ``samples``.

    An empty sample set gives NaN figures and n = 0, so a benchmark that
    measured nothing says so instead of printing zeros.
    """
    arr = np.asarray(list(samples), dtype=float)
    out: dict[str, float] = {}
    if arr.size == 0:
        for p in percentiles:
            out[f"p{p:g}"] = math.nan
        out.update(max=math.nan, mean=math.nan, n=0)
        return out
    for p in percentiles:
        out[f"p{p:g}"] = float(np.percentile(arr, p))
    out.update(max=float(arr.max()), mean=float(arr.mean()), n=int(arr.size))
    return out


def rate_ci95_pct(k: int, n: int) -> tuple[float, float]:
    """95 % Wilson score interval (lower, upper) in % of ``k`` events in ``n`` trials (NaN for n = 0).

    Wilson (scipy's binomtest), not the normal approximation: the rates benchmarks report sit near 0 %
    and 100 % (false commands, accuracy at 20 dB), where the normal interval leaves [0, 100].
    """
    if n <= 0:
        return (math.nan, math.nan)
    from scipy.stats import binomtest

    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=0.95, method="wilson")
    return (100.0 * float(ci.low), 100.0 * float(ci.high))


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if value != 0 and (abs(value) >= 1e5 or abs(value) < 1e-3):
            return f"{value:.3e}"
        return f"{value:.3f}"
    return str(value)


def print_table(title: str, header: Sequence[str], rows: Sequence[Sequence[Any]], file=None) -> None:
    """Print an aligned text table (benchmarks are programs: stdout is their output)."""
    file = file or sys.stdout
    cells = [list(map(str, header))] + [[_fmt(v) for v in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    line = "  ".join("-" * w for w in widths)
    file.write(f"\n{title}\n{line}\n")
    for k, r in enumerate(cells):
        file.write("  ".join(c.rjust(w) if k else c.ljust(w) for c, w in zip(r, widths, strict=False)) + "\n")
        if k == 0:
            file.write(line + "\n")
    file.flush()


def write_json(path: str | Path | None, data: Mapping[str, Any]) -> None:
    """Write ``data`` as JSON to ``path`` (nothing when path is None)."""
    if not path:
        return
    Path(path).write_text(json.dumps(data, indent=2, sort_keys=False, default=float) + "\n")

"""rtctl.bench.report: the interval benchmarks print beside their rates."""

import math

import pytest

from rtctl.bench.report import rate_ci95_pct

CLOSED_FORM_TOL_PCT = 1e-6  # percentage points: the same formula, float round-off


def test_wilson_interval_matches_the_closed_form():
    # Wilson score interval for 6 of 600, z = 1.959964: centre (k + z^2/2) / (n + z^2), half width
    # z / (n + z^2) * sqrt(k (n - k) / n + z^2 / 4)
    k, n, z = 6, 600, 1.959963985
    centre = (k + z * z / 2) / (n + z * z)
    half = z / (n + z * z) * math.sqrt(k * (n - k) / n + z * z / 4)
    lo, hi = rate_ci95_pct(k, n)
    assert lo == pytest.approx(100 * (centre - half), abs=CLOSED_FORM_TOL_PCT)
    assert hi == pytest.approx(100 * (centre + half), abs=CLOSED_FORM_TOL_PCT)
    assert lo < 1.0 < hi  # 1 % measured on 600 clips does not pin the rate to 1 %


def test_interval_stays_inside_0_to_100_at_the_edges_and_is_nan_without_trials():
    lo, hi = rate_ci95_pct(0, 600)
    assert lo == 0.0 and 0.0 < hi < 1.0
    lo, hi = rate_ci95_pct(600, 600)
    assert 99.0 < lo < 100.0 and hi == pytest.approx(100.0)
    assert all(math.isnan(v) for v in rate_ci95_pct(0, 0))

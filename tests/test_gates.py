"""The gates' chi-square quantiles (our closed-form CDF, inverted) against scipy.stats."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from strapnav.ekf.gates import chi2_cdf, chi2_ppf


@pytest.mark.parametrize("dof", [1, 2, 3, 4, 5, 6, 9])
def test_chi2_quantiles_match_scipy(dof: int) -> None:
    for p in (1e-4, 0.05, 0.5, 0.9, 0.95, 0.99, 0.997, 0.999, 0.9999, 0.999999):
        assert chi2_ppf(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-11, abs=1e-13)
    x = np.array([1e-6, 0.1, 1.0, 3.0, 7.8, 20.0, 60.0])
    np.testing.assert_allclose([chi2_cdf(v, dof) for v in x], chi2.cdf(x, dof), rtol=1e-12, atol=1e-15)


def test_chi2_bad_arguments() -> None:
    with pytest.raises(ValueError, match="dof"):
        chi2_cdf(1.0, 0)
    with pytest.raises(ValueError, match="p must be"):
        chi2_ppf(1.0, 3)
    assert chi2_ppf(0.0, 3) == 0.0 and chi2_cdf(-1.0, 2) == 0.0


def test_replay_does_not_import_scipy_stats_or_filterpy() -> None:
    """Start-up cost: a replay needs neither (about 2 s of imports on a 2-core machine)."""
    import subprocess
    import sys

    code = ("import sys, strapnav.pipeline, strapnav.ekf.packing, strapnav.commands.replay; "
            "print(sorted(m for m in ('scipy.stats', 'filterpy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout

"""The 95 % circle: radius holding 95 % of the 2-D position distribution, not 2 sigma of an axis."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, optimize, stats

from fusion._kernel import RADIUS95_TABLE, radius95


def _exact_radius(sigma_major: float, sigma_minor: float) -> float:
    rho = sigma_minor / sigma_major

    def inside(c: float) -> float:
        if rho == 0.0:
            return 2 * stats.norm.cdf(c) - 1

        def integrand(x: float) -> float:
            return stats.norm.pdf(x) * (2 * stats.norm.cdf(math.sqrt(max(c * c - rho * rho * x * x, 0.0))) - 1)

        return integrate.quad(integrand, -c / rho, c / rho, epsabs=1e-13, epsrel=1e-12)[0]

    return sigma_major * optimize.brentq(lambda c: inside(c) - 0.95, 1.0, 3.0, xtol=1e-13)


def test_circular_case_is_2_4477_sigma() -> None:
    assert radius95(4.0, 0.0, 4.0) == pytest.approx(2.0 * math.sqrt(-2 * math.log(0.05)), rel=1e-9)
    assert RADIUS95_TABLE[-1] == pytest.approx(math.sqrt(-2 * math.log(0.05)), rel=1e-10)


def test_degenerate_case_is_the_one_dimensional_quantile() -> None:
    assert radius95(9.0, 0.0, 0.0) == pytest.approx(3.0 * stats.norm.ppf(0.975), rel=1e-9)
    assert radius95(0.0, 0.0, 0.0) == 0.0


@pytest.mark.parametrize("rho", [0.05, 0.23, 0.5, 0.61, 0.87, 0.99])
def test_table_interpolation_against_numerical_integration(rho: float) -> None:
    got = radius95(1.0, 0.0, rho * rho)
    assert got == pytest.approx(_exact_radius(1.0, rho), rel=5e-4)


@pytest.mark.parametrize(
    "cov",
    [
        [[25.0, 0.0], [0.0, 25.0]],
        [[30.0, 12.0], [12.0, 8.0]],
        [[2.0, -1.9], [-1.9, 2.0]],
        [[400.0, 0.0], [0.0, 1.0]],
    ],
)
def test_monte_carlo_coverage_is_95_percent(cov: list[list[float]]) -> None:
    rng = np.random.default_rng(42)
    samples = rng.multivariate_normal([0.0, 0.0], cov, size=400_000)
    r = radius95(cov[0][0], cov[0][1], cov[1][1])
    inside = np.mean(np.hypot(samples[:, 0], samples[:, 1]) <= r)
    # binomial sigma at n = 400k: 0.00034; 0.5 % radius error moves coverage by ~0.1 %
    assert inside == pytest.approx(0.95, abs=0.0015)
    # and it is not two sigma of the larger axis (the classic mistake)
    assert r != pytest.approx(2 * math.sqrt(max(cov[0][0], cov[1][1])), rel=1e-3)

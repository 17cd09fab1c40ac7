"""Derive the rational tanh of crop_marl/rl/fused.py (``tanh_rows``) and measure its error.

    python tools/fit_tanh.py

tanh(x) ≈ x·P(u)/Q(u) with u = x²/c² on |x| ≤ c = 9 (beyond it tanh is within 2.4e-8 of ±1, less
than half a float32 ulp of 1, so the kernel clamps), P of degree 4, Q of degree 4, P(0) = Q(0) = 1.
The fit minimises the largest absolute error over a dense grid by Lawson's iteration: weighted least
squares of the linearised residual x·P(u) − tanh(x)·Q(u), each point's weight multiplied by the
square root of its last error until the errors level out. It prints the coefficients (float64; the
kernel rounds them to float32) and the error of the float32 evaluation the kernel does (Horner in u,
one division), against float64 tanh.
"""

from __future__ import annotations

import numpy as np

CLAMP = 9.0
P_TERMS, Q_TERMS = 5, 4  # P: u⁰…u⁴; Q: 1 + u¹…u⁴


def fit(iterations: int = 200) -> tuple[np.ndarray, np.ndarray, float]:
    """(p, q, error): P's and Q's coefficients from u⁰ up, and the fit's largest absolute error
    in float64 (the best of the iterations)."""
    x = np.unique(np.concatenate([np.linspace(0, CLAMP, 100_001), np.geomspace(1e-5, 1, 10_001)]))
    u, y = (x / CLAMP) ** 2, np.tanh(x)
    # P(0) = Q(0) = 1: tanh(x) = x·(1 + …), so small inputs keep their relative precision and
    # nothing is scaled by a rounded constant (a P(0) of 0.99999991 rounds to 1 − 2 ulps in
    # float32, which shrinks every output a little)
    powers_p = u[:, None] ** np.arange(1, P_TERMS)
    powers_q = u[:, None] ** np.arange(1, Q_TERMS + 1)
    design = np.concatenate([x[:, None] * powers_p, -y[:, None] * powers_q], 1)
    weights, denominator = np.full(len(x), 1 / len(x)), np.ones(len(x))
    best: tuple[np.ndarray, np.ndarray, float] | None = None
    for _ in range(iterations):
        scale = np.sqrt(weights) / denominator
        solution, *_ = np.linalg.lstsq(design * scale[:, None], (y - x) * scale, rcond=None)
        p = np.concatenate([[1.0], solution[: P_TERMS - 1]])
        q = np.concatenate([[1.0], solution[P_TERMS - 1 :]])
        denominator = np.polyval(q[::-1], u)
        error = np.abs(x * np.polyval(p[::-1], u) / denominator - y)
        if best is None or error.max() < best[2]:
            best = (p, q, float(error.max()))
        weights = weights * np.sqrt(error + 1e-300)
        weights /= weights.sum()
    assert best is not None
    return best


def evaluate_float32(p: np.ndarray, q: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The kernel's arithmetic in numpy float32: clamp, Horner in u, one division, at most 1, the
    sign."""
    x = x.astype(np.float32)
    a = np.minimum(np.abs(x), np.float32(CLAMP))
    u = a * a * np.float32(1 / CLAMP**2)
    num, den = np.float32(p[-1]), np.float32(q[-1])
    for coef in p[-2::-1]:
        num = num * u + np.float32(coef)
    for coef in q[-2::-1]:
        den = den * u + np.float32(coef)
    return np.copysign(np.minimum(a * num / den, np.float32(1.0)), x)


def main() -> None:
    p, q, error = fit()
    print("P:", ", ".join(repr(float(v)) for v in p))
    print("Q:", ", ".join(repr(float(v)) for v in q))
    print(f"fit's largest absolute error (float64): {error:.2e}")
    grid = np.geomspace(1e-30, 12, 200_001)
    x = np.concatenate([np.linspace(-12, 12, 2_000_001), grid, -grid]).astype(np.float32)
    exact = np.tanh(x.astype(np.float64))
    diff = np.abs(evaluate_float32(p, q, x).astype(np.float64) - exact)
    ulps = diff / np.spacing(np.abs(exact).astype(np.float32))
    print(f"float32 evaluation: largest |error| {diff.max():.2e}, largest {ulps.max():.1f} ulps")
    assert (np.polyval(q[::-1], np.linspace(0, 1, 10_001)) > 0).all(), "Q has a root in [0, 1]"


if __name__ == "__main__":
    main()

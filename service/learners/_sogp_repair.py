"""Safe-mode repair of an SOGP posterior that has lost positive-definiteness (numpy, O(M³)).

Why: OTL's recursions carry Q ≈ K⁻¹ and C = K⁻¹ΣK⁻¹ − K⁻¹ (Σ: posterior covariance of the latent
function at the BVs). When Σ ≪ K (small noise, much repeated data) C is the small difference of
huge numbers, round-off makes Σ indefinite and the updates diverge. The repair rebuilds both from
first principles in whitened coordinates, where the constraint is simple:

    K = L Lᵀ (Cholesky, with jitter if needed)      Q ← L⁻ᵀ L⁻¹
    S = L⁻¹ Σ L⁻ᵀ = I + Lᵀ C L                      exact posterior: 0 ≺ S ⪯ I
    S ← V clip(λ, S_FLOOR, 1) Vᵀ (eigen-decomposition) C ← L⁻ᵀ (S − I) L⁻¹

so afterwards the latent variance k* + kᵀCk = γ + zᵀSz (z = L⁻¹k) is ≥ 0 and ≤ k*. The mean
weights α are kept (non-finite rows, which the kernels never produce, would be zeroed).
"""
from __future__ import annotations

import numpy as np

from ffcomp.service.learners import _sogp_kernels as kern

# Smallest posterior/prior variance ratio kept in any whitened direction: far below any real
# posterior (σ²/(n·a) for n repeats), far above the round-off that made it indefinite.
S_FLOOR = 1e-10
_JITTERS = (0.0, 1e-12, 1e-10, 1e-8, 1e-6)


def gram(bv: np.ndarray, m: int, par: np.ndarray) -> np.ndarray:
    """K_BV with the very kernel values the compiled code uses."""
    k = np.empty((m, m))
    for i in range(m):
        kern.kernel_vector(bv[i], bv, m, par, k[i])
    return 0.5 * (k + k.T)


def _cholesky_with_jitter(k: np.ndarray, amp: float) -> np.ndarray:
    eye = np.eye(k.shape[0])
    for jitter in _JITTERS:
        try:
            return np.linalg.cholesky(k + (jitter * amp) * eye)
        except np.linalg.LinAlgError:
            continue
    raise np.linalg.LinAlgError("BV Gram matrix is not positive definite even with jitter")


def repair(bv: np.ndarray, alpha: np.ndarray, c: np.ndarray, q: np.ndarray, m: int,
           par: np.ndarray) -> None:
    """Rebuild Q and C of the first m BVs in place."""
    if m == 0:
        return
    amp = float(par[kern.P_AMP])
    l_factor = _cholesky_with_jitter(gram(bv, m, par), amp)
    l_inv = np.linalg.solve(l_factor, np.eye(m))
    q_new = l_inv.T @ l_inv
    c_old = c[:m, :m]
    if np.isfinite(c_old).all():
        s = np.eye(m) + l_factor.T @ c_old @ l_factor
        s = 0.5 * (s + s.T)
        lam, vec = np.linalg.eigh(s)
        s_new = (vec * np.clip(lam, S_FLOOR, 1.0)) @ vec.T
    else:  # nothing sensible left of the covariance: fall back to the prior (S = I)
        s_new = np.eye(m)
    c_new = l_inv.T @ (s_new - np.eye(m)) @ l_inv
    q[:m, :m] = 0.5 * (q_new + q_new.T)
    c[:m, :m] = 0.5 * (c_new + c_new.T)
    bad = ~np.isfinite(alpha[:m]).all(axis=1)
    if bad.any():
        alpha[:m][bad] = 0.0

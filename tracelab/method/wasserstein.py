"""2-Wasserstein distance and barycenters of Gaussians (docs/method.md §3).

For Gaussians N(m1, S1), N(m2, S2)::

    W2^2 = |m1 - m2|^2 + Tr(S1 + S2 - 2 (S1^1/2 S2 S1^1/2)^1/2)

The equal-weight barycenter of two Gaussians is the midpoint of the W2 geodesic: mean
(m1 + m2)/2 and covariance ((I + T)/2) S1 ((I + T)/2) with the optimal map
T = S1^-1/2 (S1^1/2 S2 S1^1/2)^1/2 S1^-1/2.  For more than two Gaussians (or unequal
weights) the covariance is the fixed point of
S <- S^-1/2 (sum_i w_i (S^1/2 S_i S^1/2)^1/2)^2 S^-1/2 (Alvarez-Esteban et al. 2016).

Matrix square roots use the symmetric eigendecomposition (covariances are symmetric
positive semi-definite); tiny negative eigenvalues from round-off are clipped to 0.
"""

from __future__ import annotations

import numpy as np

__all__ = ["sqrtm_psd", "w2_distance", "barycenter", "barycenter2"]


def sqrtm_psd(S: np.ndarray, inverse: bool = False) -> np.ndarray:
    """Symmetric square root (or inverse square root) of PSD matrices, batched over
    leading axes."""
    S = 0.5 * (S + np.swapaxes(S, -1, -2))
    w, V = np.linalg.eigh(S)
    w = np.clip(w, 0.0, None)
    if inverse:
        tol = w.max(axis=-1, keepdims=True) * S.shape[-1] * np.finfo(float).eps
        if np.any(w <= tol):
            raise np.linalg.LinAlgError("matrix is singular: no inverse square root")
        f = 1.0 / np.sqrt(w)
    else:
        f = np.sqrt(w)
    return (V * f[..., None, :]) @ np.swapaxes(V, -1, -2)


def w2_distance(m1, S1, m2, S2) -> np.ndarray:
    """2-Wasserstein distance between N(m1, S1) and N(m2, S2) (batched over leading axes)."""
    m1, m2 = np.asarray(m1, float), np.asarray(m2, float)
    S1, S2 = np.asarray(S1, float), np.asarray(S2, float)
    r1 = sqrtm_psd(S1)
    cross = sqrtm_psd(r1 @ S2 @ r1)
    tr = np.trace(S1 + S2 - 2.0 * cross, axis1=-2, axis2=-1)
    d2 = np.sum((m1 - m2) ** 2, axis=-1) + np.clip(tr, 0.0, None)
    return np.sqrt(d2)


def barycenter2(m1, S1, m2, S2) -> tuple[np.ndarray, np.ndarray]:
    """Equal-weight W2 barycenter of two Gaussians: the geodesic midpoint (closed form)."""
    m1, m2 = np.asarray(m1, float), np.asarray(m2, float)
    S1, S2 = np.asarray(S1, float), np.asarray(S2, float)
    r1 = sqrtm_psd(S1)
    r1i = sqrtm_psd(S1, inverse=True)
    T = r1i @ sqrtm_psd(r1 @ S2 @ r1) @ r1i
    eye = np.eye(S1.shape[-1])
    M = 0.5 * (eye + T)
    S = M @ S1 @ np.swapaxes(M, -1, -2)
    return 0.5 * (m1 + m2), 0.5 * (S + np.swapaxes(S, -1, -2))


def barycenter(means, covs, weights=None, tol: float = 1e-10, max_iter: int = 200):
    """W2 barycenter of n Gaussians (fixed-point iteration of Alvarez-Esteban et al.).

    ``means`` (n, d), ``covs`` (n, d, d), ``weights`` (n,) summing to 1 (default equal).
    Returns ``(mean (d,), cov (d, d))``.
    """
    means = np.asarray(means, float)
    covs = np.asarray(covs, float)
    n = means.shape[0]
    w = np.full(n, 1.0 / n) if weights is None else np.asarray(weights, float) / np.sum(weights)
    m = w @ means
    S = np.einsum("i,ijk->jk", w, covs)
    for _ in range(max_iter):
        r = sqrtm_psd(S)
        ri = sqrtm_psd(S, inverse=True)
        inner = np.einsum("i,ijk->jk", w, sqrtm_psd(r @ covs @ r))
        S_new = ri @ inner @ inner @ ri
        S_new = 0.5 * (S_new + S_new.T)
        if np.linalg.norm(S_new - S) <= tol * max(1.0, np.linalg.norm(S)):
            S = S_new
            break
        S = S_new
    return m, S

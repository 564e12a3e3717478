"""Marker fusion along the sensors' rays: each observation's error is anisotropic.

A depth camera places a marker from a pixel and a depth; the two err differently. Across the
ray the error is the blob centroid's (a fraction of a pixel, times z / f, plus a partly
covered blob's shift); along it, the corona's depth. On the simulated rig the error across
the ray is about three times the error along it (docs/markers.md, "Marker fusion, step by
step", step 5), so a sensor that sees a marker from the side pins down what another's depth
leaves open.

Observation i of a marker, from a sensor at C_i, has the unit ray r_i = (V_i - C_i) / |V_i - C_i|
and, with its predicted error e_i and the ratio rho = sigma_along / sigma_across, the covariance

    Sigma_i = e_i^2 (rho^2 r_i r_i^T + (I - r_i r_i^T)).

The fused marker is the best linear unbiased combination (information form):

    Lambda_i = e_i^-2 (rho^-2 r_i r_i^T + (I - r_i r_i^T)),
    X = (sum_i Lambda_i)^-1 sum_i Lambda_i V_i,

and its scalar predicted error the one of an observation with that covariance's trace,
e_f = sqrt(trace((sum_i Lambda_i)^-1) / (rho^2 + 2)): a lone observation keeps its e_i. With
rho = 1 this is the paper's weighted fusion with w_i = e_i^-2.
"""

from __future__ import annotations

import numpy as np

__all__ = ["fuse_along_rays"]


def fuse_along_rays(
    V: np.ndarray,
    e_cm: np.ndarray,
    keep: np.ndarray,
    centres: np.ndarray,
    rho: float,
    floor_cm: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Fuse K markers seen by up to S sensors (module docstring).

    V (S, K, 3) m world positions; e_cm (S, K) predicted errors (floored at floor_cm);
    keep (S, K) which to use; centres (S, K, 3) m the observing sensor's optical centre in the
    world; rho: sigma_along / sigma_across (0 < rho). Returns (X (K, 3) m, e_f (K,) cm), NaN
    where a marker has no kept observation.
    """
    ray = V - centres
    norm = np.linalg.norm(ray, axis=-1, keepdims=True)
    r = np.where(keep[..., None], ray / np.maximum(norm, 1e-9), 0.0)  # (S, K, 3)
    s2 = np.where(keep, np.maximum(e_cm, floor_cm) / 100.0, 1.0) ** 2  # (S, K) m^2
    rr = np.einsum("ski,skj->skij", r, r)
    eye = np.eye(3)
    # Lambda_i = e_i^-2 (rho^-2 r r^T + (I - r r^T))
    info = (rr / rho**2 + (eye - rr)) / s2[..., None, None]
    info = np.where(keep[..., None, None], info, 0.0)
    total = info.sum(0)  # (K, 3, 3)
    Vz = np.where(keep[..., None], V, 0.0)
    b = np.einsum("skij,skj->ki", info, Vz)
    seen = np.any(keep, axis=0)  # np.any: an array type for the stubs
    # a marker with no kept observation: a harmless identity to invert, NaN out
    total = np.where(seen[:, None, None], total, eye)
    cov = np.linalg.inv(total)
    X = np.einsum("kij,kj->ki", cov, b)
    e_f = np.sqrt(np.trace(cov, axis1=1, axis2=2) / (rho**2 + 2.0)) * 100.0
    X = np.where(seen[:, None], X, np.nan)
    return X, np.where(seen, e_f, np.nan)

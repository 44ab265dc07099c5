"""The sampled-data kernels of the learning (ecu.learning): speeds and torques arrive as
interval means over (t_{k−1}, t_k], angles are exact at the instants t_k, and the ISG equation
is applied through the triangle kernel Λ_k (the second difference of the angle).  Pure numerics."""
from __future__ import annotations

import numpy as np


def kernel_average(a: np.ndarray) -> np.ndarray:
    """(a[k−1] + 10·a[k] + a[k+1])/12 for k = 1…n−2."""
    return (a[:-2] + 10.0 * a[1:-1] + a[2:]) / 12.0


def interval_kernel_mean(u: np.ndarray) -> np.ndarray:
    """Triangle-kernel average at t_k (k = 1…n−2) of a signal given as interval means u[k] over
    (t_{k−1}, t_k]: (−u[k−1] + 13·u[k] + 13·u[k+1] − u[k+2])/24, the cubic through the four
    interval means integrated over (t_k − T/2, t_k + T/2]; the last row, lacking u[k+2], falls
    back to ½(u[k] + u[k+1]).  The plain ½(u[k] + u[k+1]) is a boxcar, not the kernel: at 14.5 Hz
    and 100 Hz it passes 0.867 of an oscillation where the kernel passes sinc²(ωT/2) = 0.932 (the
    rule here 0.923), and the speed-controlled ISG torque oscillates at the drivetrain mode."""
    u = np.asarray(u, float)
    out = 0.5 * (u[1:-1] + u[2:])
    if len(u) >= 4:
        out[:-1] = (-u[:-3] + 13.0 * u[1:-2] + 13.0 * u[2:-1] - u[3:]) / 24.0
    return out


def sinc2(x):
    out = np.ones_like(x)
    nz = np.abs(x) > 1e-9
    out[nz] = (np.sin(x[nz]) / x[nz]) ** 2
    return out


def support_rows(mask: np.ndarray) -> np.ndarray:
    """Kernel rows k = 1…n−2 where samples k−1, k, k+1 all are in mask (the kernel's support)."""
    mask = np.asarray(mask, bool)
    return mask[:-2] & mask[1:-1] & mask[2:]

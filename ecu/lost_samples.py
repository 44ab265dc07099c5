"""Lost samples in the learning's regressions (ecu.learning): a sample whose speed (and ISG
torque) was lost is an estimate, and its error becomes an unknown of the rows it touches: an
angle offset for every later row (step_columns), or errors tied to the rows around the loss
(lost_isg_columns).  Row helpers give each unknown's column.  Pure numerics."""
from __future__ import annotations

import numpy as np

from .kernels import interval_kernel_mean, kernel_average


def step_rows(j: int, n_samples: int) -> np.ndarray:
    """Λ(H_j) per kernel row: the kernel average of the unit step at sample j (what a speed error
    at j does to every later angle, per unit of T·δ)."""
    step = np.zeros(n_samples)
    step[j:] = 1.0
    return kernel_average(step)


def difference_rows(j: int, n_samples: int) -> np.ndarray:
    """∂(m[k+1] − m[k])/∂m[j] per kernel row r ↔ k = r+1: +1 in row j−2, −1 in row j−1."""
    out = np.zeros(n_samples - 2)
    for r, sign in ((j - 2, 1.0), (j - 1, -1.0)):
        if 0 <= r < len(out):
            out[r] = sign
    return out


def torque_rows(j: int, n_samples: int) -> np.ndarray:
    """∂ū/∂u[j] per kernel row: interval_kernel_mean's weights of sample j."""
    impulse = np.zeros(n_samples)
    impulse[j] = 1.0
    return interval_kernel_mean(impulse)


def step_columns(lost: np.ndarray, blocks: np.ndarray, sel: np.ndarray, with_samples: bool = False) -> list:
    """Columns for the angle offsets that lost samples leave: a speed lost at sample j is an
    estimate, and its error δ shifts every later angle by T·δ, so in kernel rows the angle
    regressors carry δ·Λ(H_j), H_j the unit step at j: 1/12 in row j−1, 11/12 in row j, 1 after.
    One unknown per lost sample whose step falls inside a block of rows (elsewhere the blocks'
    own intercepts absorb it), restricted to that block; only columns that add rank are kept."""
    n = len(lost) - 2
    out = []
    for b in range(blocks.shape[1]):
        rows = np.flatnonzero(sel & (blocks[:, b] > 0))
        if len(rows) < 2:
            continue
        basis = [blocks[rows, b]]                  # the block's offset column (its row weights)
        for j in np.flatnonzero(lost):
            col = step_rows(j, len(lost))[rows] * blocks[rows, b]
            if np.ptp(col) == 0.0 or np.linalg.matrix_rank(np.column_stack(basis + [col])) <= len(basis):
                continue
            basis.append(col)
            full = np.zeros(n)
            full[rows] = col
            out.append((j, b, full) if with_samples else full)
    return out


def lost_isg_columns(lost_isg: np.ndarray, sel: np.ndarray, ts: float, g_torque: float, g_angle: float,
                     weight: np.ndarray) -> list[np.ndarray]:
    """Columns for the errors of a lost ISG sample j's estimates (speed δ, torque ε) in the
    ω̇_ISG-form rows (row r ↔ sample k = r+1, differencing m_I[k+1] − m_I[k]): δ enters rows
    j−2 and j−1 through the difference (∓δ/T) and every later row through the ISG angle
    (−g_β·w·T·δ·Λ(H_j)), ε rows j−3…j through ū (g_u·ε times interval_kernel_mean's weights).
    The products with the coefficients g_u = 1/J_ISG, g_β = β/J_ISG are taken from the previous
    solve (fit_isg_side iterates).  Unlike a free angle offset, δ is tied to the rows around the
    loss, so the block of rows keeps one intercept."""
    n_samples = len(lost_isg)
    out = []
    for j in np.flatnonzero(lost_isg):
        speed = -difference_rows(j, n_samples) / ts - g_angle * weight * ts * step_rows(j, n_samples)
        torque = g_torque * torque_rows(j, n_samples)
        out += [c for c in (speed, torque) if np.any(c[sel] != 0.0)]
    return out


def independent_columns(base: np.ndarray, extra: list[np.ndarray], rows) -> list[np.ndarray]:
    """The columns of `extra` that add rank to `base` on the regression's rows (`rows`, a
    row_operator; greedy, in order)."""
    unit = lambda m: m / np.maximum(np.sqrt(np.sum(m * m, axis=0)), 1e-300)
    kept, mat = [], unit(rows(base))
    rank = np.linalg.matrix_rank(mat, tol=1e-8)
    for col in extra:
        trial = np.column_stack([mat, unit(rows(col)[:, None])])
        r = np.linalg.matrix_rank(trial, tol=1e-8)
        if r > rank:
            kept.append(col)
            mat, rank = trial, r
    return kept

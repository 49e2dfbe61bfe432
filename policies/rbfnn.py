"""A Gaussian RBF network that learns the lumped unknown term online (the paper's Eq. 4).

    S_r(Z) = exp(-||Z - o_r||^2 / (2 sigma^2)),     f_hat(Z) = W_hat^T S(Z)

Eq. (4) as printed has ||Z - o|| unsquared; the Gaussian RBF of the adaptive-NN literature it
follows (Ge & Wang 2002, "Adaptive neural control of uncertain MIMO nonlinear systems", IEEE TNN
13(1); Sanner & Slotine 1992) squares it, and so do we.

What is learned: the lumped unknown term of a controller built on the nominal model -- the true
translational NED acceleration minus the nominal model's at the same state and command (model
mismatch + external force + current), which the env reports as ``info["lumped"]``.

Our choices (documented, tuned on the `tuning` scenario only):

- Input Z = the agent's measured NED velocity (3), the variable the mismatch (damping, Coriolis,
  current drag) depends on; 3 centres per axis on [-span, span] (27 nodes) plus a constant node that
  carries the slowly varying part (current, the low-frequency force).
- Adaptation by a series-parallel identifier (Polycarpou & Ioannou 1991; Ioannou & Sun, *Robust
  Adaptive Control*, Sec. 8.5): v_hat_dot = a_nom + f_hat + k_o (v - v_hat); W_hat_dot =
  Gamma (S(Z) v_err^T - sigma W_hat), with sigma-modification and a projection that keeps every
  output's weight vector inside a ball of radius w_max (bounded weights). The identifier error
  v - v_hat is available at every step from the agent's own measurements, whatever the controller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from auv_marl.jit import kernel

__all__ = ["RBFConfig", "RBFNetwork", "RBFNNEstimators"]


@dataclass(frozen=True)
class RBFConfig:
    centres_per_axis: int = 3
    """Centres per input axis (grid)."""
    span: float = 0.5
    """Centres on [-span, span] per axis, m/s."""
    width: float = 0.35
    """Gaussian width sigma, m/s."""
    gain: float = 25.0
    """Adaptation gain Gamma."""
    leakage: float = 0.02
    """sigma-modification."""
    observer_gain: float = 10.0
    """k_o of the identifier, 1/s."""
    w_max: float = 10.0
    """Bound on each output's weight-vector norm."""

    def __post_init__(self):
        if self.centres_per_axis < 1 or self.width <= 0 or self.gain <= 0 or self.observer_gain <= 0:
            raise ValueError(f"RBFConfig: sizes, width and gains must be positive, got {self}")
        if self.leakage < 0 or self.w_max <= 0:
            raise ValueError(f"RBFConfig: leakage must be >= 0 and w_max > 0, got {self}")


class RBFNetwork:
    """A Gaussian RBF layer with a constant node, its centres on a grid: the features S(Z) of many
    inputs at once, Z (M, dim) -> (M, nodes); the estimate of a row is W^T S(Z) with its own
    weights W (nodes, outputs) (:class:`RBFNNEstimators`)."""

    def __init__(self, centres: np.ndarray, width: float):
        self.centres = np.asarray(centres, dtype=float)
        self.width = float(width)
        self.n_nodes = self.centres.shape[0] + 1

    @classmethod
    def grid(cls, dim: int, per_axis: int, span: float, width: float) -> RBFNetwork:
        """``per_axis`` centres per input axis on [-span, span] (one at 0 when ``per_axis = 1``)."""
        axis = np.linspace(-span, span, per_axis) if per_axis > 1 else np.zeros(1)
        centres = np.stack(np.meshgrid(*([axis] * dim), indexing="ij"), -1).reshape(-1, dim)
        return cls(centres, width)

    def features(self, Z: np.ndarray) -> np.ndarray:
        """S(Z) (M, nodes) of the inputs Z (M, dim): the Gaussians, then the constant node."""
        return _features_kernel(np.asarray(Z, dtype=float), self.centres, 2 * self.width**2)


@kernel
def _features_kernel(Z, c, den):
    M, dim = Z.shape
    R = c.shape[0]
    S = np.empty((M, R + 1))
    for m in range(M):
        for r in range(R):
            d2 = 0.0
            for k in range(dim):
                e = Z[m, k] - c[r, k]
                d2 += e * e
            S[m, r] = math.exp(-d2 / den)
        S[m, R] = 1.0
    return S


@kernel
def _correct_kernel(W, S, error, on, step_gain, leak, w_max):
    """W += dt gain (S e' - leakage W) for the rows ``on``, then each output's weight vector
    projected into the ball of radius w_max; in place."""
    M, nodes, out = W.shape
    for m in range(M):
        if not on[m]:
            continue
        for i in range(nodes):
            for j in range(out):
                st = S[m, i] * error[m, j] - leak[m] * W[m, i, j]
                W[m, i, j] += st * step_gain[m]
        for j in range(out):
            n2 = 0.0
            for i in range(nodes):
                n2 += W[m, i, j] * W[m, i, j]
            norm = math.sqrt(n2)
            if norm > w_max[m]:
                f = w_max[m] / norm
                for i in range(nodes):
                    W[m, i, j] *= f


@kernel
def _estimate_kernel(S, W):
    M, nodes, out = W.shape
    f = np.zeros((M, out))
    for m in range(M):
        for i in range(nodes):
            s = S[m, i]
            for j in range(out):
                f[m, j] += s * W[m, i, j]
    return f


class RBFNNEstimators:
    """Online estimates of the lumped unknown NED acceleration of M rows (the module docstring):
    one grid of centres for the batch (:class:`RBFNetwork`), weights per row (M, nodes, 3), the
    gains per row (a stacked :class:`RBFConfig`). Each step :meth:`correct` adapts with the
    identifier error of the prediction made last step, and :meth:`predict` forms f_hat(Z) and
    propagates the identifier over the coming step under the nominal acceleration of the command
    that will be held."""

    def __init__(self, config, rows: int, dim: int = 3):
        per_axis = np.unique(np.asarray(config.centres_per_axis))
        span, width = np.unique(np.asarray(config.span)), np.unique(np.asarray(config.width))
        if per_axis.size != 1 or span.size != 1 or width.size != 1:
            raise ValueError(
                "RBFNNEstimators: one grid (centres_per_axis, span, width) for every row of a batch"
            )
        self.config, self.rows = config, rows
        self.net = RBFNetwork.grid(dim, int(per_axis[0]), float(span[0]), float(width[0]))
        self.W = np.zeros((rows, self.net.n_nodes, 3))
        self.v_hat = np.zeros((rows, 3))
        self.has_v_hat = np.zeros(rows, bool)
        self.S = np.zeros((rows, self.net.n_nodes))
        self.estimate = np.zeros((rows, 3))

    def reset(self, rows) -> None:
        self.W[rows] = 0.0
        self.v_hat[rows] = 0.0
        self.has_v_hat[rows] = False
        self.S[rows] = 0.0
        self.estimate[rows] = 0.0

    def correct(self, v_meas: np.ndarray, dt: float) -> np.ndarray:
        """Adapt with the identifier error of last step's prediction (rows that made one)."""
        if self.has_v_hat.any():
            c, M = self.config, self.rows
            _correct_kernel(
                self.W,
                self.S,
                np.asarray(v_meas, dtype=float) - self.v_hat,
                self.has_v_hat,
                dt * np.broadcast_to(np.asarray(c.gain, float), (M,)),
                np.ascontiguousarray(np.broadcast_to(np.asarray(c.leakage, float), (M,))),
                np.ascontiguousarray(np.broadcast_to(np.asarray(c.w_max, float), (M,))),
            )
        return self.estimate

    def predict(self, v_meas: np.ndarray, a_nom: np.ndarray, Z: np.ndarray, dt: float) -> np.ndarray:
        """f_hat (M, 3) at the inputs Z (M, 3), and the identifier propagated over dt under a_nom."""
        self.S = self.net.features(Z)
        self.estimate = _estimate_kernel(self.S, self.W)
        v_hat = np.where(self.has_v_hat[:, None], self.v_hat, v_meas)
        ko = np.broadcast_to(np.asarray(self.config.observer_gain, float), (self.rows,))[:, None]
        self.v_hat = v_hat + dt * (a_nom + self.estimate + ko * (v_meas - v_hat))
        self.has_v_hat[:] = True
        return self.estimate

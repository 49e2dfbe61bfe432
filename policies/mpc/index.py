"""What the formulations share: the variable index of the sparse QP and the named data of one
solve (instead of 11- and 8-tuples)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

__all__ = ["VariableIndex", "QPData", "Solution"]


@dataclass(frozen=True)
class VariableIndex:
    """Where each variable of the sparse QP sits in its vector z = [u_0..u_{N-1} (3N),
    x_1..x_N with x_k = (p_k, v_k) (6N), s (ns)]; the condensed QP's vector is w = [s (ns),
    u_0..u_{N-1} (3N)] (:meth:`cu`, :meth:`cs`)."""

    N: int
    """Horizon, steps."""
    ns: int
    """Avoidance slots (obstacles + neighbours), one slack each."""

    @property
    def nu(self) -> int:
        return 3 * self.N

    @property
    def nx(self) -> int:
        return 6 * self.N

    @property
    def nz(self) -> int:
        """Length of the sparse QP's variable vector."""
        return self.nu + self.nx + self.ns

    def iu(self, k: int) -> int:
        """Index of u_k (k = 0..N-1) in the sparse variable vector."""
        return 3 * k

    def ip(self, k: int) -> int:
        """Index of p_k (k = 1..N)."""
        return 3 * self.N + 6 * (k - 1)

    def iv(self, k: int) -> int:
        """Index of v_k (k = 1..N)."""
        return 3 * self.N + 6 * (k - 1) + 3

    def islack(self, j: int) -> int:
        """Index of slack s_j in the sparse variable vector."""
        return self.nu + self.nx + j

    def cs(self, j: int) -> int:
        """Index of slack s_j in the condensed variable vector."""
        return j

    def cu(self, k: int) -> int:
        """Index of u_k in the condensed variable vector."""
        return self.ns + 3 * k


class QPData(NamedTuple):
    """What changes from one solve to the next."""

    p0: np.ndarray
    """Measured position (3,), m (NED)."""
    v0: np.ndarray
    """Measured NED velocity (3,), m/s."""
    pr: np.ndarray
    """Reference positions at t + h k, k = 1..N (N, 3)."""
    vr: np.ndarray
    """Reference velocities (N, 3)."""
    ar: np.ndarray
    """Reference accelerations (N, 3)."""
    A_f: np.ndarray
    """Force map tau_xyz = A_f u + b_f at the current attitude and velocity (3, 3)."""
    b_f: np.ndarray
    """Its offset (3,), N."""
    tau_hi: np.ndarray
    """Force limits kept, ``|tau_xyz| <= tau_hi`` (3,), N."""
    normals: np.ndarray
    """Half-space normals n_jk (ns, N, 3) (an inactive slot: 0)."""
    centres: np.ndarray
    """Half-space centres c_jk (ns, N, 3)."""
    dists: np.ndarray
    """Required distances d_j (ns,) (an inactive slot: -1e3)."""


class Solution(NamedTuple):
    """One solve's plan and diagnostics."""

    u: np.ndarray
    """Inputs u_0..u_{N-1} (N, 3)."""
    p: np.ndarray
    """Planned positions p_1..p_N (N, 3)."""
    v: np.ndarray
    """Planned velocities (N, 3)."""
    s: np.ndarray
    """Slacks (ns,)."""
    status: str
    iterations: int
    seconds: float

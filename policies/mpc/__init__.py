"""Model predictive control of each vehicle's translation, solved as a QP (DAQP or Clarabel).

The model is the paper's Eq. (6): through the nominal inverse dynamics (plus the RBFNN estimate f_hat
of the unknown term) each vehicle's NED translation is a double integrator p_ddot = u. Over a
horizon of N steps of length h, with u held over each step (exact discretisation)::

    minimise   sum_{k=1}^{N-1} q_p |p_k - p_ref,k|^2 + q_v |v_k - v_ref,k|^2      (stage)
             + sum_axes [p_N - p_ref,N; v_N - v_ref,N]^T P_f [.]                    (terminal, DARE)
             + sum_{k=0}^{N-1} r |u_k - a_ref,k|^2                                  (effort)
             + rho sum_j s_j + rho_q/2 sum_j s_j^2                                   (exact penalty)
    subject to p_{k+1} = p_k + h v_k + h^2/2 u_k,  v_{k+1} = v_k + h u_k,  (p_0, v_0) measured
               -f tau_max <= A u_k + b <= f tau_max                    (body-frame force limits)
               n_jk^T (p_k - c_jk) >= d_j - s_j,  s_j >= 0               (obstacles, neighbours)

where tau_xyz = A u + b is the nominal force map at the current attitude and velocity
(:meth:`auv_marl.policies.common.NominalModel.force_map`), and each obstacle (or neighbour) j is a
half-space linearised about the previous plan shifted by the time since it was made (that is the
warm start: Clarabel is an interior-point solver and takes no primal warm start); its normal n_jk is
the outward normal of the obstacle at the shifted plan's point. P_f is the solution of the discrete
algebraic Riccati equation of one axis (so the unconstrained problem is the infinite-horizon LQR
beyond N).

The package: :mod:`.config` (:class:`MPCConfig`, the DARE terminal weight), :mod:`.index` (the
variable index both formulations share and the named data of a solve), :mod:`.sparse` (Clarabel),
:mod:`.condensed` (DAQP), :mod:`.problem` (:class:`MPCProblem`, the three statements of one QP),
:mod:`.batched` (:class:`MPCBatch`, the controller over M rows at once).

Three statements of the one problem: :meth:`MPCProblem.cvxpy_problem` is the readable one, with
cvxpy ``Parameter`` s (DPP, checked in the tests); :meth:`MPCProblem.solve` gives Clarabel the sparse
matrices once and updates only what changes (q, b, and the values of A under a fixed sparsity
pattern, which Clarabel allows with presolve off); :meth:`MPCProblem.solve_daqp` eliminates the states
(p = p_free + S_p u, the condensed QP in u and s alone, whose Hessian never changes) and solves it with
DAQP's dual active-set method (Arnstrom, Bemporad & Axehill 2022, "A dual active-set solver for
embedded quadratic programming using recursive LDL' updates", IEEE TAC 67(8)) in the force coordinates
w_k = A_f u_k, where the force limits are simple bounds and the Hessian 2 H (x) diag(1/m^2) is the same
for every row and step (A_f = diag(m) R'): a row's DAQP model is set up once and warm started from its
last working set, and the avoidance half-spaces are screened (added only for the slots the solution
violates; the optimum of a convex QP is unchanged by constraints it satisfies, so the result is the
full QP's). Tests hold all three solutions equal. DAQP is the default: on this
problem (5 avoidance slots, 20 steps) it needs a few active-set changes a solve where Clarabel needs
~10 interior-point iterations on a 530-row KKT system (``auv-marl bench mpc``); Clarabel stays the
reference and the retry when DAQP fails. A small quadratic weight on the slacks keeps the condensed
Hessian positive definite; the L1 penalty stays exact.

Design choices: the first input becomes the held command until the next trigger; sampled
periodically every P steps, the MPC plans in steps of the hold (the registry sets ``step`` to the
hold when it is longer, keeping the prediction span), so its first move is blocked over the hold;
event-triggered, the rule re-solves when the held command makes the state leave the prediction.
Heading is held toward the reference heading by the shared heading law. On a solver failure or
infeasibility the controller falls back, for that step, to the backstepping law and counts it; it
never raises.
"""

from .batched import SHORTCUT_STATUS, SOLVER_STATUS, MPCBatch
from .config import MPCConfig, terminal_weight
from .index import QPData, Solution, VariableIndex
from .problem import MPCProblem

__all__ = [
    "MPCConfig",
    "MPCProblem",
    "MPCBatch",
    "SOLVER_STATUS",
    "SHORTCUT_STATUS",
    "terminal_weight",
    "QPData",
    "Solution",
    "VariableIndex",
]

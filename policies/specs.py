"""The method registry's data: every method declared once, as a :class:`MethodSpec` in :data:`SPECS`.

A spec holds what the rest of the project reads about a method: its description, the paper's
label, colour, controller family, trigger rule, tuning search space and defaults (the method list,
the tuning's spaces, the figures' colours and the tables' paper names are read from here). This
module is data only and imports nothing of the policies, so that every module of them may read it:
:mod:`~auv_marl.policies.parameters` (a method's parameters), :mod:`~auv_marl.policies.rl` (the
learned methods) and :mod:`~auv_marl.policies.registry`, which builds the teams (and re-exports
:data:`SPECS` and :class:`MethodSpec`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["MethodSpec", "LearnedPolicy", "SPECS", "learned_methods", "scripted_methods", "ENV_ACTION_SIZE"]

# ---------------------------------------------------------------------- the search spaces
#: parameter -> (scale, low, high); "log" draws log-uniformly, "lin" uniformly, "pow2" one of the
#: powers of two from low to high (a categorical dimension).
_BS = {
    "bs.k1": ("log", 0.2, 2.0),
    "bs.k2": ("log", 0.5, 5.0),
    "bs.filter_wn": ("log", 2.0, 20.0),
    "apf.gain": ("log", 0.1, 3.0),
    "apf.influence": ("lin", 1.0, 4.0),
    "apf.v_max": ("lin", 0.3, 1.0),
}
_FT = {"bs.alpha1": ("log", 0.02, 0.5), "bs.beta1": ("log", 0.01, 0.3)}
_NN = {"nn.gain": ("log", 5.0, 100.0), "nn.observer_gain": ("log", 2.0, 30.0)}
_MPC = {"mpc.q_pos": ("log", 0.5, 20.0), "mpc.q_vel": ("log", 0.2, 5.0), "mpc.filter_wn": ("log", 0.5, 5.0)}
_HEADING = ("log", 2.0, 6.0)  # the shared heading law's natural frequency, rad/s, tuned per method
_STATIC = {"etm.sigma": ("log", 0.01, 0.5), "etm.eps": ("log", 0.005, 0.2)}
#: the sampling period of a periodic baseline, in control steps: one of 1, 2, 4, ..., 64 ("pow2")
_PERIOD = ("pow2", 1, 64)

# ---------------------------------------------------------------------- the learned methods' training
#: their initial action spread (log of PPO's Gaussian's std; SB3's default is 0, std 1). Measured:
#: at std ~1 the trigger policy learned to trigger at random (58 % of steps, 9.6 cm on paper_wc1
#: when sampled) with a mean just below the threshold, so the deterministic policy that is evaluated
#: almost never triggered (3.1 %, 9.4 m). A small spread keeps what is trained close to what is
#: evaluated.
_SPREAD_TRIGGER, _SPREAD_PPO = -1.5, -1.0


ENV_ACTION_SIZE = 5
"""The env's action per agent, ``[X, Y, Z, N, trigger]`` (:class:`~auv_marl.layout.ObsLayout`'s
``action_shape``)."""


@dataclass(frozen=True)
class LearnedPolicy:
    """How a learned method's policy meets the env: what :mod:`~auv_marl.policies.rl` computes for
    it, and how ``auv-marl train`` trains it."""

    extra_inputs: int
    """How many numbers :class:`~auv_marl.policies.rl.Features` appends to the observation (the
    policy network's input is the observation and these)."""
    base: str | None = None
    """The scripted method whose controller computes the command on a trigger, every step (its
    tuned parameters): the policy then chooses only *whether* to trigger, one action component.
    None: end to end, the policy's action is the env's own ``[X, Y, Z, N, trigger]``."""
    hyper: dict = field(default_factory=dict)
    """Its PPO hyperparameters over the training's shared ones
    (:data:`auv_marl.experiments.train.HYPER`)."""

    @property
    def action_size(self) -> int:
        """Components of the policy's action."""
        return ENV_ACTION_SIZE if self.base is None else 1

    @property
    def trigger_index(self) -> int:
        """Which component of the policy's action is the trigger (thresholded at 0)."""
        return ENV_ACTION_SIZE - 1 if self.base is None else 0


@dataclass(frozen=True)
class MethodSpec:
    """One method, declared once: what :func:`~auv_marl.policies.registry.build`, the tuning, the
    tables and the figures need."""

    name: str
    description: str
    """One line for ``auv-marl list`` and the report."""
    label: str
    """The paper's name for it ("This paper", "Method 1", ...), or "(variant)", "(ablation)"."""
    colour: str
    """Its colour in every figure."""
    family: str
    """The controller: "pd", "backstepping" (also rbfnn / detm) or "mpc"."""
    rule: str
    """Its trigger rule: "periodic", "static", "dynamic" or "prediction"."""
    space: dict = field(default_factory=dict)
    """Its tuning search space (``auv-marl tune``)."""
    defaults: dict = field(default_factory=dict)
    """Parameters it differs in from the shared dataclass defaults (below the tuned ones)."""
    estimator: bool = False
    """A backstepping family member with the RBFNN estimator."""
    thresholds: tuple[str, ...] = ()
    """The rule's threshold parameters, scaled together by one factor in a threshold sweep (the
    report's fronts); empty for a periodic method, whose front is its period."""
    policy: LearnedPolicy | None = None
    """A learned method's policy interface (None: a scripted method). Its policy is the checkpoint
    in ``policies/trained/<name>/`` (written by ``auv-marl train``), not parameters."""

    @property
    def learned(self) -> bool:
        """A learned method (:attr:`policy` given)."""
        return self.policy is not None

    @property
    def periodic(self) -> bool:
        """Time-triggered with the sampling period a tuning dimension (``trig.every``)."""
        return self.rule == "periodic" and "trig.every" in self.space

    @property
    def every_step(self) -> bool:
        """Time-triggered at every step (the tuning's choice rule takes every front point)."""
        return self.rule == "periodic" and not self.periodic

    @property
    def paper(self) -> bool:
        """One of the paper's compared methods (Tables 2 and 3)."""
        return not self.label.startswith("(")


SPECS: dict[str, MethodSpec] = {
    s.name: s
    for s in (
        MethodSpec(
            "etm_mpc",
            "This paper: MPC (QP stated in cvxpy, solved by DAQP/Clarabel) + RBFNN estimate + command "
            "filter, distributed error-state ETM with a dynamic variable (the paper's 'dynamic variables'; "
            "Girard 2015's rule)",
            "This paper",
            "#d62728",
            "mpc",
            "dynamic",
            {
                **_MPC,
                **_NN,
                "mpc.heading_wn": _HEADING,
                "etm.sigma": ("log", 0.01, 0.5),
                "etm.lam": ("log", 0.1, 10.0),
                "etm.theta": ("log", 0.1, 10.0),
                "etm.eps": ("log", 0.005, 0.2),
            },
            thresholds=("etm.sigma", "etm.eps"),
        ),
        MethodSpec(
            "etm_mpc_prediction",
            "(variant) the same controller with the prediction-error ETM of the event-triggered MPC "
            "literature (held-command prediction against the measurement and the plan)",
            "(variant)",
            "#ff9896",
            "mpc",
            "prediction",
            {
                **_MPC,
                **_NN,
                "mpc.heading_wn": _HEADING,
                "etm.delta": ("log", 0.01, 0.2),
                "etm.max_interval": ("log", 0.5, 4.0),
                "etm.residual_filter": ("log", 0.02, 0.3),
            },
            thresholds=("etm.delta",),
        ),
        MethodSpec(
            "rbfnn",
            "Method 1: adaptive RBFNN command-filtered fixed-time backstepping, static ETM",
            "Method 1",
            "#1f77b4",
            "backstepping",
            "static",
            {**_BS, **_FT, **_NN, "bs.heading_wn": _HEADING, **_STATIC},
            estimator=True,
            thresholds=("etm.sigma", "etm.eps"),
        ),
        MethodSpec(
            "detm",
            "Method 2: command-filtered fixed-time backstepping, distributed static ETM",
            "Method 2",
            "#2ca02c",
            "backstepping",
            "static",
            {
                **_BS,
                **_FT,
                "bs.heading_wn": _HEADING,
                "bs.consensus": ("lin", 0.0, 0.6),
                "etm.sigma": ("log", 0.01, 0.5),
                "etm.eps": ("log", 0.005, 0.2),
            },
            {"bs.consensus": 0.3},
            thresholds=("etm.sigma", "etm.eps"),
        ),
        MethodSpec(
            "backstepping",
            "Backstepping: dynamic-surface backstepping on the nominal model, fixed-threshold ETM",
            "Backstepping",
            "#9467bd",
            "backstepping",
            "static",
            {**_BS, "bs.heading_wn": _HEADING, "etm.eps": ("log", 0.01, 0.3)},
            {
                "bs.filter": "first_order",
                "bs.filter_wn": 10.0,
                "bs.alpha1": 0.0,
                "etm.sigma": 0.0,
                "etm.eps": 0.05,
            },
            thresholds=("etm.eps",),
        ),
        MethodSpec(
            "backstepping_periodic",
            "(periodic baseline) the same dynamic-surface backstepping, sampled periodically; the period "
            "(1-64 steps) a tuning dimension, each period with its own gains",
            "(periodic)",
            "#8c564b",
            "backstepping",
            "periodic",
            {**_BS, "bs.heading_wn": _HEADING, "trig.every": _PERIOD},
            {"bs.filter": "first_order", "bs.filter_wn": 10.0, "bs.alpha1": 0.0},
        ),
        MethodSpec(
            "mpc",
            "(periodic baseline) the same MPC as etm_mpc, sampled periodically and knowing its command is "
            "held; the period (1-64 steps) a tuning dimension, each period with its own gains",
            "(periodic)",
            "#ff7f0e",
            "mpc",
            "periodic",
            {**_MPC, **_NN, "mpc.heading_wn": _HEADING, "trig.every": _PERIOD},
        ),
        MethodSpec(
            "rl_ppo",
            "(learned) end-to-end PPO choosing the normalised command and the trigger, one policy "
            "shared by every agent, trained on the env's reward (auv-marl train)",
            "(learned)",
            "#17becf",
            "learned",
            "learned",
            # its formation-error estimate (position, velocity) and the leaky integral of its position part
            policy=LearnedPolicy(extra_inputs=6 + 3, hyper={"log_std_init": _SPREAD_PPO}),
        ),
        MethodSpec(
            "rl_trigger",
            "(learned) learned event triggering (Baumann et al. 2018): PPO decides when the "
            "backstepping base controller's command is sent, trained on the env's reward",
            "(learned)",
            "#bcbd22",
            "learned",
            "learned",
            # the change of the error state since the last trigger, and the command now less the one held
            policy=LearnedPolicy(
                extra_inputs=6 + 4, base="backstepping", hyper={"log_std_init": _SPREAD_TRIGGER}
            ),
        ),
        MethodSpec(
            "pd",
            "(reference) PD with nominal-model feedforward, triggered every step",
            "(reference)",
            "#7f7f7f",
            "pd",
            "periodic",
            {"pd.wn": ("log", 0.3, 4.0), "pd.heading_wn": _HEADING},
        ),
    )
}
"""Every method, registered once; :data:`~auv_marl.policies.registry.METHODS`, the tuning's
spaces, the figures' colours and the tables' paper names are read from here."""


def learned_methods() -> tuple[str, ...]:
    """The learned methods' names (a :attr:`MethodSpec.policy`), in :data:`SPECS`' order: what
    ``auv-marl train -m`` accepts."""
    return tuple(name for name, s in SPECS.items() if s.learned)


def scripted_methods() -> tuple[str, ...]:
    """The scripted methods' names, in :data:`SPECS`' order."""
    return tuple(name for name, s in SPECS.items() if not s.learned)

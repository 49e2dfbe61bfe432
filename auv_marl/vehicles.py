"""Vehicle parameter presets, each number with its source.

The default vehicle is the BlueROV2 Heavy as identified in

    F. von Benzon, F. F. Sørensen, E. Uth, J. Jouffroy, J. Liniger, S. Pedersen,
    "An Open-Source Benchmark Simulator: Control of a BlueROV2 Underwater Robot",
    J. Mar. Sci. Eng. 10(12):1898, 2022 -- Table A1 (model parameters) and Table 4
    (generalised force limits).

Frames and symbols follow Fossen, *Handbook of Marine Craft Hydrodynamics and Motion Control*,
2nd ed., Wiley 2021 (NED inertial frame, body axes x forward, y starboard, z down; CO = the body
origin, CG = centre of gravity, CB = centre of buoyancy).

A :class:`Vehicle` is frozen data. :meth:`Vehicle.params` packs it into the flat float vector that
the compiled dynamics kernel in :mod:`auv_marl.dynamics` reads, so heterogeneous teams (and a true
plant that differs from the controllers' nominal model) are just different rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from .dynamics import N_PARAMS
from .layout import POSITION_BOUND
from .validation import number, vector

__all__ = ["Vehicle", "bluerov2_heavy", "PARAM_SIZE", "VEHICLE_PRESETS", "MAX_PARAMETER"]


MAX_PARAMETER = 1e6
"""The largest magnitude of any vehicle parameter, in its SI unit (a thousand tonnes, a
meganewton, 10^6 rad/s; the BlueROV2's largest is 1,000 kg/m^3 of water): beyond it the model's
products (inertia x wn^2, m x r_g^2) would leave the float range long before they mean anything."""


@dataclass(frozen=True)
class Vehicle:
    """Rigid-body, hydrodynamic and actuator parameters of one vehicle (SI units).

    Defaults: BlueROV2 Heavy, von Benzon et al. 2022, Table A1 unless noted.
    """

    name: str = "bluerov2_heavy"
    """Free-form label."""
    mass: float = 13.5
    """m, kg (Table A1)."""
    volume: float = 0.0134
    """Displaced volume nabla, m^3 (Table A1 prints 0.0134; 0.0135 would make the vehicle exactly
    neutral at rho = 1000: we keep the printed value, so the vehicle is 0.98 N heavy in fresh water,
    which every controller's nominal model knows through g(eta))."""
    rho: float = 1000.0
    """Water density, kg/m^3 (Table A1: 1000; use 1025 for sea water)."""
    gravity: float = 9.82
    """g, m/s^2 (Table A1)."""
    inertia: tuple[float, float, float] = (0.26, 0.23, 0.37)
    """I_x, I_y, I_z about CO = CG, kg m^2 (Table A1); products of inertia are zero."""
    r_g: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """CG in body axes relative to CO, m (Table A1)."""
    r_b: tuple[float, float, float] = (0.0, 0.0, -0.01)
    """CB in body axes relative to CO, m (Table A1: 1 cm above CG)."""
    added_mass: tuple[float, float, float, float, float, float] = (6.36, 7.12, 18.68, 0.189, 0.135, 0.222)
    """Magnitudes of X_udot, Y_vdot, Z_wdot (kg) and K_pdot, M_qdot, N_rdot (kg m^2); M_A = diag
    (Table A1)."""
    linear_damping: tuple[float, float, float, float, float, float] = (13.7, 0.0, 33.0, 0.0, 0.8, 0.0)
    """Magnitudes of X_u, Y_v, Z_w (N s/m), K_p, M_q, N_r (N m s) (Table A1)."""
    quadratic_damping: tuple[float, float, float, float, float, float] = (
        141.0,
        217.0,
        190.0,
        1.19,
        0.47,
        1.5,
    )
    """Magnitudes of ``X_u|u|, Y_v|v|, Z_w|w|`` (N s^2/m^2), ``K_p|p|, M_q|q|, N_r|r|`` (N m s^2)
    (Table A1)."""
    tau_max: tuple[float, float, float, float, float, float] = (85.0, 85.0, 120.0, 26.0, 14.0, 22.0)
    """Generalised force limits ``|X|, |Y|, |Z|`` (N) and ``|K|, |M|, |N|`` (N m) (von Benzon 2022,
    Table 4)."""
    radius: float = 0.4
    """Radius of the collision sphere, m. The BlueROV2 Heavy frame is 0.457 x 0.575 x 0.254 m
    (Blue Robotics datasheet); half its diagonal is 0.39 m."""
    stabiliser_wn: float = 10.0
    """Natural frequency of the onboard roll/pitch stabiliser, rad/s. Our choice: ArduSub's
    Stabilize mode holds roll and pitch on the real vehicle; we model it as a PD on phi and theta
    whose gains place the linearised (rigid-body + added) inertia's poles at this frequency. Zero
    turns the stabiliser off."""
    stabiliser_zeta: float = 0.9
    """Damping ratio of the stabiliser."""
    heading_wn: float = 10.0
    """Natural frequency of the onboard heading autopilot, rad/s, used where a scenario's
    ``action_mode = "heading"`` makes the action's N component a heading set-point. Our choice, the
    same design as the roll/pitch stabiliser: a PD on the wrapped heading error with the rate
    feed-forward, N = I_z (wn^2 (psi_sp - psi) + 2 zeta wn (r_ff - r)) on the rigid-body + added
    yaw inertia I_z, within the N limit (Fossen 2021, Sec. 15.3, PID pole placement, without the
    integral, so the autopilot keeps no state: a yaw moment d leaves an offset d / (I_z wn^2),
    0.03 rad for paper_wc1's largest)."""
    heading_zeta: float = 0.9
    """Damping ratio of the heading autopilot."""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for f in ("inertia", "tau_max"):
            set_(
                self,
                f,
                vector(f"vehicle.{f}", getattr(self, f), 3 if f == "inertia" else 6, 0.0, strict=True),
            )
        for f in ("r_g", "r_b"):
            set_(self, f, vector(f"vehicle.{f}", getattr(self, f), 3))
        for f in ("added_mass", "linear_damping", "quadratic_damping"):  # magnitudes
            set_(self, f, vector(f"vehicle.{f}", getattr(self, f), 6, 0.0))
        for f in ("mass", "volume", "rho", "gravity"):
            set_(self, f, number(f"vehicle.{f}", getattr(self, f), 0.0))
        # at most the observation's position bound, so that every clearance stays finite
        set_(self, "radius", number("vehicle.radius", self.radius, 0.0, high=POSITION_BOUND))
        for f in ("stabiliser_wn", "stabiliser_zeta", "heading_wn", "heading_zeta"):
            set_(self, f, number(f"vehicle.{f}", getattr(self, f), 0.0, strict=False))
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name != "name" and max(map(abs, v if isinstance(v, tuple) else (v,))) > MAX_PARAMETER:
                raise ValueError(
                    f"vehicle.{f.name} must be at most {MAX_PARAMETER:g} in magnitude "
                    f"(auv_marl.vehicles.MAX_PARAMETER), got {v}"
                )

    # ----------------------------------------------------------------- derived quantities
    @property
    def weight(self) -> float:
        """W = m g, N."""
        return self.mass * self.gravity

    @property
    def buoyancy(self) -> float:
        """B = rho g nabla, N."""
        return self.rho * self.gravity * self.volume

    @property
    def M_RB(self) -> np.ndarray:
        """Rigid-body inertia matrix about CO (Fossen 2021, Eq. 3.44), 6x6."""
        m = self.mass
        rg = np.asarray(self.r_g)
        S = np.array([[0.0, -rg[2], rg[1]], [rg[2], 0.0, -rg[0]], [-rg[1], rg[0], 0.0]])
        Ig = np.diag(self.inertia)
        Ib = Ig - m * S @ S  # parallel-axis theorem (Fossen 2021, Eq. 3.36); Ig given about CG
        M = np.zeros((6, 6))
        M[:3, :3] = m * np.eye(3)
        M[:3, 3:] = -m * S
        M[3:, :3] = m * S
        M[3:, 3:] = Ib
        return M

    @property
    def M_A(self) -> np.ndarray:
        """Hydrodynamic added mass, diag(-X_udot, ..., -N_rdot), 6x6."""
        return np.diag(self.added_mass)

    @property
    def M(self) -> np.ndarray:
        """M = M_RB + M_A."""
        return self.M_RB + self.M_A

    @property
    def stabiliser_gains(self) -> tuple[float, float, float, float]:
        """(kp_roll, kd_roll, kp_pitch, kd_pitch) of the onboard PD, from wn and zeta."""
        M = self.M
        wn, zeta = self.stabiliser_wn, self.stabiliser_zeta
        jx, jy = M[3, 3], M[4, 4]
        return (jx * wn**2, 2 * zeta * wn * jx, jy * wn**2, 2 * zeta * wn * jy)

    @property
    def heading_gains(self) -> tuple[float, float]:
        """(kp_psi, kd_psi) of the heading autopilot, from ``heading_wn`` and ``heading_zeta``."""
        jz, wn, zeta = self.M[5, 5], self.heading_wn, self.heading_zeta
        return (jz * wn**2, 2 * zeta * wn * jz)

    def params(self) -> np.ndarray:
        """The flat parameter vector read by the compiled kernel (layout in ``dynamics.P_*``)."""
        from . import dynamics as d  # local import: dynamics owns the layout

        p = np.zeros(PARAM_SIZE)
        M = self.M
        p[d.P_M] = M.reshape(-1)
        p[d.P_MINV] = np.linalg.inv(M).reshape(-1)
        p[d.P_DL] = self.linear_damping
        p[d.P_DQ] = self.quadratic_damping
        p[d.P_W] = self.weight
        p[d.P_B] = self.buoyancy
        p[d.P_RG] = self.r_g
        p[d.P_RB] = self.r_b
        p[d.P_STAB] = self.stabiliser_gains
        p[d.P_TMAX] = self.tau_max
        p[d.P_HEAD] = (*self.heading_gains, 0.0)  # enabled by the scenario's action mode
        return p

    # --------------------------------------------------------------------- variants
    def with_mismatch(self, mass: float = 0.0, added_mass: float = 0.0, damping: float = 0.0) -> Vehicle:
        """The true plant for a nominal model: relative errors on mass (and rotational inertia),
        added mass, and linear + quadratic damping. The displaced volume scales with the mass so the
        vehicle keeps its trim (W - B changes in proportion): the mismatch is in the dynamics, not an
        unknown ballast."""
        for name, v in (("mass", mass), ("added_mass", added_mass), ("damping", damping)):
            if not (math.isfinite(v) and v > -1.0):
                raise ValueError(f"mismatch.{name}: relative error must be finite and > -1, got {v!r}")
        s = 1.0 + mass
        return replace(
            self,
            mass=self.mass * s,
            volume=self.volume * s,
            inertia=tuple(i * s for i in self.inertia),
            added_mass=tuple(a * (1.0 + added_mass) for a in self.added_mass),
            linear_damping=tuple(a * (1.0 + damping) for a in self.linear_damping),
            quadratic_damping=tuple(a * (1.0 + damping) for a in self.quadratic_damping),
        )

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


#: Number of floats in :meth:`Vehicle.params`.
PARAM_SIZE = N_PARAMS  # the layout is dynamics.PARAM_LAYOUT


def bluerov2_heavy(rho: float = 1000.0, **overrides) -> Vehicle:
    """The BlueROV2 Heavy of von Benzon et al. 2022 (Table A1), in water of density ``rho``."""
    return Vehicle(rho=rho, **overrides)


VEHICLE_PRESETS = {"bluerov2_heavy": bluerov2_heavy}

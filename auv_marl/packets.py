"""What a vehicle broadcasts: the packet's layout, and the stage that fills it from what the
sender knows. Read this module to know everything a follower can learn of another vehicle.

A packet always carries the sender's *measured* position, NED velocity, heading and yaw rate and
the time stamp of its send step. Only its feed-forward field, the acceleration, has options
(:data:`PACKET_ACCELERATIONS`, set by ``channel.packet_acceleration``):

``reference`` (the default)
    The acceleration of the reference the sender tracks, as it knows it: the leader's own
    reference path's acceleration now (it holds the pre-set path exactly); a follower's, the
    acceleration in the leader's last packet it holds (zero before it has one). This is what a
    leader-follower design broadcasts as feed-forward: the time-varying reference state and its
    derivative, which consensus tracking needs its followers to know (Ren 2007, "Multi-vehicle
    consensus with a time-varying reference state", Systems & Control Letters 56(7-8); for marine
    vehicles, Ghabcheloo et al. 2009, "Coordinated path-following in the presence of communication
    losses and time delays", SIAM J. Control Optim. 48(1)). Computable from the sender's own
    information: a test shows it.
``zero``
    Zero: the listener extrapolates at constant velocity.
``commanded``
    The acceleration the sender's controller intends, supplied by the sender: the action then
    ends with three more values, that NED acceleration (m/s^2; :func:`~auv_marl.layout.action_size`),
    which the env clips to +-50 m/s^2 and puts in the packet unchanged. The registry's methods
    supply their own: the MPC family its plan's acceleration now, the others the nominal model's
    under the new command plus their estimate of the unknown acceleration where they keep one
    (:meth:`auv_marl.policies.batch.BatchPolicy.act`).
``imu``
    The sender's inertial estimate: its accelerometer's specific force (:class:`IMUModel`: a
    turn-on bias and white noise), rotated to NED by its *measured* attitude, plus gravity (so an
    attitude error leaks about g times that error into the horizontal axes), through a first-order
    low-pass filter.
``nominal``
    The sender's nominal model's acceleration under the command it holds at its measured state
    (no disturbance, no current): the env's default before contract v3, kept for comparison. It is
    biased by minus the lumped disturbance (measured on paper_wc1: 0.29 m/s^2 RMS error against a
    true acceleration of 0.024 m/s^2 RMS).
``true``
    The sender's true plant acceleration at the send time: an oracle no vehicle measures, an upper
    bound for comparison, never a default.

The acceleration error of each option against the true one is measured by ``auv-marl bench
packets`` on every preset.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .validation import number

__all__ = [
    "PACKET_SIZE",
    "PKT_SENDER",
    "PKT_POS",
    "PKT_VEL",
    "PKT_ACC",
    "PKT_PSI",
    "PKT_R",
    "PKT_STAMP",
    "PACKET_ACCELERATIONS",
    "DEFAULT_PACKET_ACCELERATION",
    "ORACLE_PACKET_ACCELERATIONS",
    "SENDER_SUPPLIED",
    "INTENT_BOUND",
    "GRAVITY",
    "STATE_FRAME_BYTES",
    "DEFAULT_PACKET_RATE",
    "DEFAULT_PACKET_BYTES",
    "modem_gap_steps",
    "PLAN_MOVE_BYTES",
    "frame_bytes",
    "modem_send",
    "IMUModel",
    "IMU",
    "imu_update",
    "make_packets",
]

# --------------------------------------------------------------------------
# Packet layout
# --------------------------------------------------------------------------
PACKET_SIZE: int = 13
"""Length of one packet (float64 entries)."""
PKT_SENDER: int = 0
"""Index of the sender id (agent index, stored as a float)."""
PKT_POS: slice = slice(1, 4)
"""NED position of the sender (m), measured."""
PKT_VEL: slice = slice(4, 7)
"""NED velocity of the sender (m/s), measured."""
PKT_ACC: slice = slice(7, 10)
"""The feed-forward acceleration (m/s^2, NED): what ``channel.packet_acceleration`` names."""
PKT_PSI: int = 10
"""Heading psi of the sender (rad), measured."""
PKT_R: int = 11
"""Yaw rate r of the sender (rad/s), measured."""
PKT_STAMP: int = 12
"""Send time stamp (s)."""

PACKET_ACCELERATIONS: tuple[str, ...] = ("reference", "zero", "commanded", "imu", "nominal", "true")
"""Accepted values of ``ChannelConfig.packet_acceleration`` (see the module docstring)."""
DEFAULT_PACKET_ACCELERATION = "reference"
"""The default: what the sender knows exactly and a leader-follower design broadcasts."""
ORACLE_PACKET_ACCELERATIONS: tuple[str, ...] = ("true",)
"""The options no vehicle can compute (upper bounds, never a default)."""
SENDER_SUPPLIED: tuple[str, ...] = ("commanded",)
"""The options whose acceleration the sender's action supplies (the action grows by 3)."""
INTENT_BOUND = 50.0
"""m/s^2: the bound a supplied intended acceleration is clipped to (the observation's bound of an
acceleration field)."""

STATE_FRAME_BYTES = 27
"""Bytes of a packet's state frame as a modem would carry it (not simulated: the env keeps float64):
sender id 1, time stamp 4 (ms), position 3 x 2 (cm over +-327 m), velocity 3 x 2 (mm/s), the
acceleration 3 x 2 (0.1 mm/s^2), heading 2 and yaw rate 2 (1e-4 rad, rad/s). A channel's
``packet_bytes`` must hold it."""

PLAN_MOVE_BYTES = 8
"""Bytes of one move of a plan in a frame: X, Y, Z, N normalised, 2 bytes each."""


def frame_bytes(plan_moves: int = 1) -> int:
    """Bytes of one broadcast frame: the state frame, and under a plan-playing actuator (more than
    one move) the plan the agent's actuator plays, which the frame carries (so a listener could
    know the sender's intended moves; the observation does not show them)."""
    return STATE_FRAME_BYTES + (PLAN_MOVE_BYTES * plan_moves if plan_moves > 1 else 0)


DEFAULT_PACKET_RATE = 0.5
"""Broadcasts per second a vehicle's acoustic modem makes at most, by default: one frame per 2 s,
a 5-vehicle TDMA cycle of 2 s (0.4 s slots, short range). Acoustic links carry tens of bytes per
frame at 80 bit/s (FSK) to a few kbit/s (PSK) -- the WHOI Micro-Modem's rates, Freitag et al. 2005,
"The WHOI Micro-Modem: an acoustic communications and navigation system for multiple platforms",
OCEANS -- and multi-vehicle networks share the medium by TDMA cycles of about 1-10 s (Stojanovic &
Preisig 2009, "Underwater acoustic communication channels: propagation models and statistical
characterization", IEEE Communications Magazine 47(1), on the bandwidth limits)."""
DEFAULT_PACKET_BYTES = 32
"""Bytes one broadcast frame carries by default: the Micro-Modem's 32-byte FSK frame (Freitag et al.
2005)."""

GRAVITY = 9.81
"""m/s^2, along NED's down axis (the accelerometer's specific force is a - g)."""


@dataclass(frozen=True)
class IMUModel:
    """The sender's accelerometer and the filter of the ``imu`` packet option, per axis.

    The values are a calibrated MEMS unit's, of the class a BlueROV2-size vehicle carries (a noise
    density of 120 ug/sqrt(Hz), as the Xsens MTi-1 series' datasheet states; a turn-on bias of ~1
    mg), and the error model is the standard one of Groves 2013, "Principles of GNSS, Inertial, and
    Multisensor Integrated Navigation Systems", 2nd ed., ch. 4 (inertial sensors' error
    characteristics): specific force measured = true + bias + white noise, the noise sampled at the
    control rate with standard deviation ``noise_density / sqrt(dt)``. The estimate is rotated to
    NED by the sender's measured attitude, so an attitude error leaks ~g x (that error) into the
    horizontal axes (Groves ch. 5, inertial navigation's attitude-error coupling). The filter is a
    first-order low-pass (exponential smoothing, alpha = dt / (tau + dt)): it averages the white
    noise and a white attitude error, not the bias."""

    bias_std: float = 0.01
    """Turn-on bias, drawn once per episode and vehicle, standard deviation per axis, m/s^2 (~1 mg)."""
    noise_density: float = 1.2e-3
    """White-noise density, m/s^2/sqrt(Hz) (120 ug/sqrt(Hz))."""
    time_constant: float = 0.5
    """The low-pass filter's time constant, s."""

    def __post_init__(self):
        for f in ("bias_std", "noise_density", "time_constant"):
            object.__setattr__(self, f, number(f"IMUModel.{f}", getattr(self, f), 0.0, strict=False))

    def alpha(self, dt: float) -> float:
        """The filter's gain per control period."""
        return dt / (self.time_constant + dt)

    def sigma(self, dt: float) -> float:
        """The white noise's standard deviation per sample, m/s^2."""
        return self.noise_density / np.sqrt(dt)


IMU = IMUModel()
"""The ``imu`` option's accelerometer and filter (every vehicle's)."""


def imu_update(
    filtered: np.ndarray,
    primed: np.ndarray,
    acc_true: np.ndarray,
    R_true: np.ndarray,
    R_meas: np.ndarray,
    bias: np.ndarray,
    z: np.ndarray,
    model: IMUModel,
    dt: float,
) -> np.ndarray:
    """One sample of every vehicle's filtered inertial acceleration estimate (..., 3), NED.

    ``acc_true`` (..., 3): the true NED acceleration; ``R_true``, ``R_meas`` (..., 3, 3): body-to-NED
    rotations at the true and the measured attitude; ``bias`` (..., 3) the accelerometer's bias
    (body axes); ``z`` (..., 3) standard normals; ``primed`` (...) whether ``filtered`` holds an
    earlier sample (else the filter starts at this one). Pure: returns the new filtered estimate."""
    g = np.array([0.0, 0.0, GRAVITY])
    f_body = np.einsum("...ji,...j->...i", R_true, acc_true - g)  # R^T (a - g)
    measured = f_body + bias + model.sigma(dt) * z
    raw = np.einsum("...ij,...j->...i", R_meas, measured) + g
    a = model.alpha(dt)
    return np.where(primed[..., None], filtered + a * (raw - filtered), raw)


def make_packets(
    ids: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    acc: np.ndarray,
    psi: np.ndarray,
    stamp,
    r: np.ndarray | None = None,
) -> np.ndarray:
    """Assemble ``(..., N, PACKET_SIZE)`` packets from per-agent state (leading axes, e.g. the
    episodes of a batch, broadcast).

    Parameters
    ----------
    ids : (N,) agent ids.
    pos, vel, acc : (..., N, 3) NED position (m), velocity (m/s), acceleration (m/s^2).
    psi : (..., N) heading (rad).
    stamp : send time (s): a scalar, or one per leading index (...,).
    r : (..., N) yaw rate (rad/s); zeros when omitted.
    """
    ids = np.asarray(ids, dtype=np.float64)
    if ids.ndim != 1:
        raise ValueError(f"make_packets: ids must have shape (N,), got {ids.shape}")
    n = ids.shape[0]
    pos = np.asarray(pos, dtype=np.float64)
    lead = pos.shape[:-2]
    out = np.empty(lead + (n, PACKET_SIZE), dtype=np.float64)
    for name, arr, sl in (("pos", pos, PKT_POS), ("vel", vel, PKT_VEL), ("acc", acc, PKT_ACC)):
        arr = np.asarray(arr, dtype=np.float64)
        if arr.shape != lead + (n, 3):
            raise ValueError(f"make_packets: {name} must have shape {lead + (n, 3)}, got {arr.shape}")
        out[..., sl] = arr
    psi = np.asarray(psi, dtype=np.float64)
    if psi.shape != lead + (n,):
        raise ValueError(f"make_packets: psi must have shape {lead + (n,)}, got {psi.shape}")
    stamp = np.asarray(stamp, dtype=np.float64)
    if stamp.shape not in ((), lead):
        raise ValueError(
            f"make_packets: stamp must be a scalar (s) or of shape {lead}, got shape {stamp.shape}"
        )
    r = np.zeros(lead + (n,)) if r is None else np.asarray(r, dtype=np.float64)
    if r.shape != lead + (n,):
        raise ValueError(f"make_packets: r must have shape {lead + (n,)}, got {r.shape}")
    out[..., PKT_SENDER] = ids
    out[..., PKT_PSI] = psi
    out[..., PKT_R] = r
    out[..., PKT_STAMP] = stamp[..., None]
    return out


def modem_gap_steps(packet_rate: float, dt: float) -> int:
    """Control steps a modem of ``packet_rate`` broadcasts per second waits between broadcasts (at
    least 1; 1 for an unlimited rate: one broadcast per step)."""
    if np.isinf(packet_rate):
        return 1
    return max(1, int(np.ceil(1.0 / (packet_rate * dt) - 1e-9)))


def modem_send(
    want: np.ndarray, pending: np.ndarray, since: np.ndarray, gap: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Who broadcasts now, and who still waits, under each modem's capacity (pure, any leading axes).

    ``want``: agents that trigger now; ``pending``: agents holding a broadcast the modem could not
    send yet; ``since``: control steps since each one's last broadcast (large if none); ``gap``:
    the steps its modem needs between broadcasts (:func:`modem_gap_steps`). A broadcast wanted
    while the modem is busy is held, and sent at the first step the modem is free, carrying the
    sender's state *then* (a transmit queue of depth one: the newest state replaces what waited).
    Returns (send, pending)."""
    ask = want | pending
    free = since >= gap
    return ask & free, ask & ~free

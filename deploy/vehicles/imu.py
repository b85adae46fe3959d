"""The accelerometer: the SITL's model of it, and the MAVLink messages that carry it (issue 18).

**Model** (:class:`ImuModel`, the SITL): the body-frame specific force that MuJoCo's ``accelerometer``
sensor measures at the vehicle's centre of mass (a site ``imu`` added to the study's MJCF by
:mod:`deploy.vehicles.simquad`), averaged over the physics substeps of one control tick (an IMU's
integrating front end; with MuJoCo's Euler integrator the sensor at a substep's start is exactly the
acceleration integrated over that substep, so the tick's mean is ``Δv / T_s + g`` rotated into the body),
plus per axis a bias (``N(0, bias_initial²)`` at start, then a random walk of density ``bias_walk``) and
white noise of density ``noise_density`` (per sample ``N √rate``). One sample per control tick, stamped at
the tick's end.

**Messages**: the SITL publishes each sample as MAVLink ``HIGHRES_IMU`` (``xacc``, ``yacc``, ``zacc`` in
m/s², body FRD: at rest level ``zacc ≈ −9.81``; ``time_usec`` µs; ``fields_updated`` bits 0-2 = the three
accelerations). A real vehicle streams ``HIGHRES_IMU`` (PX4) or ``SCALED_IMU``/``SCALED_IMU2``/``SCALED_IMU3``
(ArduPilot, PX4): ``xacc``, ``yacc``, ``zacc`` in **milli-g** (mG, int16; ``1 mG = 9.80665e-3 m/s²``),
``time_boot_ms``. :func:`imu_from_mavlink` reads any of them into an :class:`ImuSample` (FRD, m/s²) and
:func:`world_vertical_accel` turns a sample into the gravity-compensated vertical acceleration the inertial
scale filter needs (``(R_wb f_FLU)_z − g``, attitude from ``ATTITUDE_QUATERNION``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

G_STANDARD = 9.80665          # the mG of SCALED_IMU (MAVLink: "milli g")
G_NOMINAL = 9.81              # the gravity the estimator removes (the study's sensors.G_NOMINAL)
HIGHRES_ACCEL_BITS = 0b111    # HIGHRES_IMU.fields_updated: xacc, yacc, zacc
IMU_MESSAGES = ("HIGHRES_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3")
FLU_TO_FRD = np.array([1.0, -1.0, -1.0])       # body FLU <-> FRD (a diagonal, its own inverse)


@dataclass(frozen=True)
class ImuSample:
    """One accelerometer sample: ``t_s`` its stamp on the vehicle clock (the end of the interval it
    averages), s; ``accel_frd_mps2`` the specific force in body FRD, m/s² (3,); ``valid``; ``source`` the
    message it came in; ``R_wb`` the attitude (body FLU to world ENU) when it arrived, or None."""
    t_s: float
    accel_frd_mps2: np.ndarray
    valid: bool = True
    source: str = "HIGHRES_IMU"
    R_wb: np.ndarray | None = None

    @property
    def accel_flu_mps2(self) -> np.ndarray:
        return FLU_TO_FRD * np.asarray(self.accel_frd_mps2, float)


@dataclass(frozen=True)
class ImuNoise:
    """Accelerometer grade per axis: white-noise density m/s²/√Hz, initial bias 1-σ m/s², bias random walk
    m/s³/√Hz. Default: a consumer MEMS (2e-3 m/s²/√Hz ≈ 200 µg/√Hz), the middle of the study's range."""
    noise_density: float = 2e-3
    bias_initial: float = 0.05
    bias_walk: float = 1e-4

    def __post_init__(self):
        for k in ("noise_density", "bias_initial", "bias_walk"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= 10.0):
                raise ValueError(f"imu {k} = {v!r}: expected a number in 0..10")


class ImuModel:
    """Noise and bias on the true mean specific force of each tick (body FLU in, :class:`ImuSample` out)."""

    def __init__(self, noise: ImuNoise | None = None, *, seed: int = 0):
        self.noise = noise or ImuNoise()
        self.rng = np.random.default_rng([int(seed), 0x18])       # its own stream: the vehicle's is untouched
        self.bias = self.noise.bias_initial * self.rng.normal(size=3)

    def sample(self, t_s: float, specific_force_flu, dt_s: float, R_wb=None) -> ImuSample:
        f = np.asarray(specific_force_flu, float).reshape(3)
        n = self.noise
        meas = f + self.bias + n.noise_density / math.sqrt(dt_s) * self.rng.normal(size=3)
        self.bias = self.bias + n.bias_walk * math.sqrt(dt_s) * self.rng.normal(size=3)
        return ImuSample(t_s=float(t_s), accel_frd_mps2=FLU_TO_FRD * meas, valid=bool(np.all(np.isfinite(meas))),
                         source="HIGHRES_IMU", R_wb=None if R_wb is None else np.asarray(R_wb, float))


# --------------------------------------------------------------------------- MAVLink

def highres_imu_fields(s: ImuSample) -> dict:
    """The ``HIGHRES_IMU`` fields of a sample (accelerations only; gyro, magnetometer, pressure 0, not flagged)."""
    a = np.asarray(s.accel_frd_mps2, float)
    return dict(time_usec=int(round(s.t_s * 1e6)), xacc=float(a[0]), yacc=float(a[1]), zacc=float(a[2]),
                xgyro=0.0, ygyro=0.0, zgyro=0.0, xmag=0.0, ymag=0.0, zmag=0.0, abs_pressure=0.0, diff_pressure=0.0,
                pressure_alt=0.0, temperature=0.0, fields_updated=HIGHRES_ACCEL_BITS if s.valid else 0, id=0)


def send_highres_imu(mav, s: ImuSample) -> None:
    """Send ``s`` as HIGHRES_IMU on a pymavlink ``MAVLink`` object (``conn.mav``)."""
    f = highres_imu_fields(s)
    mav.highres_imu_send(f["time_usec"], f["xacc"], f["yacc"], f["zacc"], f["xgyro"], f["ygyro"], f["zgyro"],
                         f["xmag"], f["ymag"], f["zmag"], f["abs_pressure"], f["diff_pressure"], f["pressure_alt"],
                         f["temperature"], f["fields_updated"], f["id"])


def imu_from_mavlink(msg, R_wb=None) -> ImuSample | None:
    """An :class:`ImuSample` (FRD, m/s²) from a HIGHRES_IMU (m/s², ``time_usec``) or SCALED_IMU/2/3 (mG,
    ``time_boot_ms``) message; None for any other message. A HIGHRES_IMU whose ``fields_updated`` does not flag
    the three accelerations, or any non-finite value, gives ``valid=False``."""
    t = msg.get_type()
    if t == "HIGHRES_IMU":
        a = np.array([msg.xacc, msg.yacc, msg.zacc], float)
        flagged = (int(msg.fields_updated) & HIGHRES_ACCEL_BITS) == HIGHRES_ACCEL_BITS
        return ImuSample(t_s=msg.time_usec / 1e6, accel_frd_mps2=a, valid=bool(flagged and np.all(np.isfinite(a))),
                         source=t, R_wb=R_wb)
    if t in ("SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3"):
        a = np.array([msg.xacc, msg.yacc, msg.zacc], float) * (G_STANDARD / 1000.0)
        return ImuSample(t_s=msg.time_boot_ms / 1000.0, accel_frd_mps2=a, valid=bool(np.all(np.isfinite(a))),
                         source=t, R_wb=R_wb)
    return None


def world_vertical_accel(s: ImuSample, R_wb, g: float = G_NOMINAL) -> float:
    """Gravity-compensated world-vertical acceleration (m/s², up) of a sample: ``(R_wb f_FLU)_z − g``."""
    R = np.asarray(R_wb, float)
    return float(R[2] @ s.accel_flu_mps2 - g)


class ImuWire:
    """The SITL's IMU link: each sample is packed as a HIGHRES_IMU frame and parsed back with pymavlink, so
    ``--vehicle sim`` flights read the accelerometer through the same message and parser as a real vehicle."""

    def __init__(self):
        import os
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil
        M = mavutil.mavlink
        self._tx = M.MAVLink(None, srcSystem=1, srcComponent=1)
        self._rx = M.MAVLink(None)

    def roundtrip(self, s: ImuSample, R_wb=None) -> ImuSample:
        f = highres_imu_fields(s)
        msg = self._tx.highres_imu_encode(**f)
        buf = msg.pack(self._tx)
        out = self._rx.parse_buffer(bytes(buf))
        if not out:
            raise ValueError("HIGHRES_IMU frame did not parse")
        return imu_from_mavlink(out[-1], R_wb=R_wb)

"""Per-joint PD gains derived from the arm's inertia, and the check that they are stable.

Pure (Pinocchio + numpy, no zenoh or viser): `core/config.py` calls `derive_gains` at load for
every gain set written as `bandwidth_rad_s` + `damping_ratio`, and `ar-puppeteer tune ROBOT`
prints the result with its stability check.

Rule: joint i is treated as a decoupled mass m_i = M_ii(q_rest) + armature_i (the joint-space
inertia matrix diagonal at the rest posture, plus the rotor inertia the plant adds), so
`kp_i = m_i wn^2` and `kd_i = 2 zeta wn m_i` give every joint the same natural frequency wn and
damping zeta. The paper's hand-set gains give joint 7 (m ~ 0.0067 kg m^2 on the URDF) kp 1, kd 1:
an overdamped pole at kp/kd = 1 rad/s, ~1 s to 63 %, while joint 1 reaches 63 % in ~90 ms; the
derived set makes them alike.

Stability (`check_stability`): the simulations integrate with semi-implicit Euler at the
sub-step `dt`, so the check is the discrete closed loop itself, linearised at the rest posture
and at sampled postures across the joint range (M varies ~20x on joint 1): the spectral radius of

    [e; v]+ = [[I - dt^2 A Kp, dt (I - dt A Kd)], [-dt A Kp, I - dt A Kd]] [e; v],  A = M^-1

must stay below 1, and `dt * max eig(M^-1 Kd)` (the explicit-damping margin the sims already
check at start) below 1. Coupling is what bites: with no armature, the derived Panda set at
30 rad/s has dt * eig = 5.5 at 1.5 ms in some postures (unstable), with 0.3/0.1 kg m^2 0.34.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ar_puppeteer.core.config import ArmGains
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.core.robot_model import RobotModel


def _model_with_armature(model: RobotModel, armature_kgm2) -> pin.Model:
    m = model.model.copy()
    m.armature = np.asarray(armature_kgm2, dtype=float).copy()
    return m


def _mass_matrix(m: pin.Model, d: pin.Data, q) -> np.ndarray:
    a = pin.crba(m, d, np.asarray(q, dtype=float))
    return np.triu(a) + np.triu(a, 1).T


def joint_inertia_kgm2(model: RobotModel, armature_kgm2, q=None) -> np.ndarray:
    """Diagonal of the joint-space inertia matrix (armature included) at `q` (default rest)."""
    m = _model_with_armature(model, armature_kgm2)
    return np.diag(_mass_matrix(m, m.createData(), model.q_rest if q is None else q)).copy()


def derive_gains(model: RobotModel, bandwidth_rad_s: float, damping_ratio: float,
                 armature_kgm2) -> ArmGains:
    """kp = m wn^2, kd = 2 zeta wn m per joint, m = M_ii(q_rest) + armature."""
    if not (math.isfinite(bandwidth_rad_s) and bandwidth_rad_s > 0
            and math.isfinite(damping_ratio) and damping_ratio > 0):
        raise ConfigError(f"gain tuning: bandwidth_rad_s and damping_ratio must be finite and > 0, "
                          f"got {bandwidth_rad_s!r}, {damping_ratio!r}")
    arm = tuple(float(a) for a in armature_kgm2)
    if len(arm) != model.nq or any(a < 0 or not math.isfinite(a) for a in arm):
        raise ConfigError(f"gain tuning: armature_kgm2 needs {model.nq} finite values >= 0, got {arm}")
    m = joint_inertia_kgm2(model, arm)
    wn = float(bandwidth_rad_s)
    kp = tuple(round(float(x), 3) for x in m * wn * wn)
    kd = tuple(round(float(x), 4) for x in 2.0 * damping_ratio * wn * m)
    return ArmGains(kp, kd, arm)


def sample_postures(model: RobotModel, n: int = 64, seed: int = 0) -> list[np.ndarray]:
    """The rest posture plus `n` uniform samples of the joint range (deterministic)."""
    rng = np.random.default_rng(seed)
    return [model.q_rest.copy()] + [rng.uniform(model.q_min, model.q_max) for _ in range(n)]


@dataclass(frozen=True)
class Stability:
    spectral_radius: float          # worst over the postures; < 1 is stable
    damping_margin: float           # worst dt * max eig(M^-1 Kd); the sims demand < 1
    dt_s: float
    postures: int

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0 and self.damping_margin < 1.0


def check_stability(model: RobotModel, gains: ArmGains, dt_s: float,
                    postures: list[np.ndarray] | None = None) -> Stability:
    """The discrete closed loop (semi-implicit Euler at `dt_s`) at every posture."""
    m = _model_with_armature(model, gains.armature_kgm2)
    d = m.createData()
    n = model.nq
    kp, kd = np.diag(gains.kp_nm_per_rad), np.diag(gains.kd_nms_per_rad)
    eye = np.eye(n)
    rho = margin = 0.0
    qs = sample_postures(model) if postures is None else postures
    for q in qs:
        a = np.linalg.inv(_mass_matrix(m, d, q))
        akp, akd = a @ kp, a @ kd
        top = np.hstack([eye - dt_s * dt_s * akp, dt_s * (eye - dt_s * akd)])
        bottom = np.hstack([-dt_s * akp, eye - dt_s * akd])
        rho = max(rho, float(np.max(np.abs(np.linalg.eigvals(np.vstack([top, bottom]))))))
        margin = max(margin, float(dt_s * np.max(np.linalg.eigvals(akd).real)))
    return Stability(rho, margin, dt_s, len(qs))


def step_times_s(inertia_kgm2: float, kp: float, kd: float, dt_s: float = 1e-3,
                 horizon_s: float = 5.0) -> tuple[float, float]:
    """t63 and t90 of one decoupled joint's unit step (semi-implicit Euler); inf if never."""
    e, v, t = 1.0, 0.0, 0.0
    t63 = t90 = math.inf
    for _ in range(int(horizon_s / dt_s)):
        v += dt_s * (-kp * e - kd * v) / inertia_kgm2
        e += dt_s * v
        t += dt_s
        if t63 == math.inf and e <= 1.0 - 0.632:
            t63 = t
        if e <= 0.1:
            t90 = t
            break
    return t63, t90


def describe(model: RobotModel, gains: ArmGains, dt_s: float) -> str:
    """A table per joint (inertia, gains, natural frequency, damping, t63/t90) and the check."""
    m_rest = joint_inertia_kgm2(model, gains.armature_kgm2)
    arm = _model_with_armature(model, gains.armature_kgm2)
    d = arm.createData()
    diags = np.array([np.diag(_mass_matrix(arm, d, q)) for q in sample_postures(model)])
    lines = [f"{'joint':<14} {'M_ii rest':>9} {'range':>15} {'kp':>9} {'kd':>8} {'wn':>6} "
             f"{'zeta':>5} {'t63 ms':>7} {'t90 ms':>7}"]
    for i, name in enumerate(model.config.arm_joints):
        kp, kd, mi = gains.kp_nm_per_rad[i], gains.kd_nms_per_rad[i], m_rest[i]
        wn = math.sqrt(kp / mi) if kp > 0 else 0.0
        zeta = kd / (2.0 * math.sqrt(kp * mi)) if kp > 0 else math.inf
        t63, t90 = step_times_s(mi, kp, kd, dt_s)
        lines.append(f"{name:<14} {mi:>9.4f} {diags[:, i].min():>7.3f}-{diags[:, i].max():<7.3f} "
                     f"{kp:>9.2f} {kd:>8.3f} {wn:>6.1f} {zeta:>5.2f} {t63 * 1e3:>7.0f} {t90 * 1e3:>7.0f}")
    st = check_stability(model, gains, dt_s)
    lines.append(f"stability at dt = {dt_s * 1e3:.2f} ms over {st.postures} postures: spectral radius "
                 f"{st.spectral_radius:.5f} (< 1), dt * max eig(M^-1 Kd) {st.damping_margin:.3f} "
                 f"(< 1): {'STABLE' if st.stable else 'UNSTABLE'}")
    return "\n".join(lines)

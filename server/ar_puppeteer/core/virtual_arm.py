"""The leader's virtual arm: a simulated, gravity-compensated PD-controlled arm.

The leader never teleports its arm to the IK solution. A simulated arm chases the target, so
what gets streamed to the follower is smooth, physically plausible motion with bounded
acceleration, and the operator sees the same dynamics the follower will exhibit.
Torques are tau = kp (q_target - q) + kd (qdot_target - qdot); gravity is compensated exactly
inside `ArmDynamics` (ABA on a zero-gravity model copy), so no gravity term appears here.

The velocity feed-forward `qdot_target` (the IK target's velocity, `set_target`) removes the PD's
lag behind a moving target: without it a joint trails a ramp by 2 zeta / wn (60 ms with the
derived gains, wn 30 rad/s, zeta 0.9), the largest stage of hand -> follower. It is applied as
the equivalent position lead, kp (q_t - q) + kd (v_t - qdot) = kp (q_t + (kd / kp) v_t - q) -
kd qdot, so the dynamics stay the one PD of `ArmDynamics.step_pd`. It is still a simulated arm
under PD: its acceleration and speed are the physics', and its speed is checked as before.
"""

from __future__ import annotations

import math

import numpy as np

from ar_puppeteer.core.config import ArmGains
from ar_puppeteer.core.dynamics import ArmDynamics
from ar_puppeteer.core.errors import ConfigError, UnstableGainsError
from ar_puppeteer.core.robot_model import RobotModel

MAX_ELAPSED_S = 0.1  # a stalled loop integrates at most this much time in one call


class VirtualArm:
    """PD + gravity compensation + ABA, advanced in fixed substeps on measured elapsed time."""

    def __init__(self, model: RobotModel, gains: ArmGains, substep_s: float = 1e-3,
                 q0: np.ndarray | None = None):
        n = model.nq
        kp, kd, arm = (np.asarray(v, dtype=float) for v in
                       (gains.kp_nm_per_rad, gains.kd_nms_per_rad, gains.armature_kgm2))
        for name, v in (("kp_nm_per_rad", kp), ("kd_nms_per_rad", kd), ("armature_kgm2", arm)):
            if v.shape != (n,):
                raise ConfigError(f"virtual arm {name}: expected {n} values (one per arm joint), "
                                  f"got shape {v.shape}")
            if not np.all(np.isfinite(v)):
                raise ConfigError(f"virtual arm {name}: values must be finite, got {v.tolist()}")
            if np.any(v < 0):
                raise UnstableGainsError(f"virtual arm {name}: values must be >= 0 (negative "
                                         f"gains or inertia diverge), got {v.tolist()}")
        if not (math.isfinite(substep_s) and 0.0 < substep_s <= MAX_ELAPSED_S):
            raise ConfigError(f"virtual arm substep_s must be in (0, {MAX_ELAPSED_S}] s, "
                              f"got {substep_s!r}")
        self.model = model
        self.gains = gains
        self.substep_s = float(substep_s)
        self._kp_list, self._kd_list = kp.tolist(), kd.tolist()
        self._dyn = ArmDynamics(model, arm, gravity_compensated=True)
        q_init = model.q_rest.copy() if q0 is None else self._vector(q0, "q0")
        self._dyn.reset(q_init)
        # Explicit damping is stable below 2; the shared check demands < 1 for headroom.
        margins = [self._dyn.check_stable(kd, self.substep_s, who="virtual arm")]
        if q0 is not None:
            self._dyn.reset(model.q_rest)
            margins.append(self._dyn.check_stable(kd, self.substep_s, who="virtual arm"))
            self._dyn.reset(q_init)
        self.stability_margin = max(margins)
        # kd / kp per joint: the position lead of one rad/s of target velocity, s
        self._lead_s = [d / p if p > 0 else 0.0 for p, d in zip(self._kp_list, self._kd_list)]
        self._keep_target(q_init.copy())
        self._remainder_s = 0.0
        self.sim_time_s = 0.0   # total simulated time, s
        self.substeps = 0       # substeps integrated since construction
        self.clamped_steps = 0  # step() calls whose elapsed time exceeded MAX_ELAPSED_S

    @classmethod
    def from_config(cls, model: RobotModel) -> "VirtualArm":
        cfg = model.config
        return cls(model, cfg.virtual_arm, substep_s=cfg.virtual_arm_substep_s)

    @property
    def q(self) -> np.ndarray:
        return self._dyn.q        # a new array on every access

    @property
    def qdot(self) -> np.ndarray:
        return self._dyn.qdot

    @property
    def target(self) -> np.ndarray:
        return self._target.copy()

    def _vector(self, x, what: str) -> np.ndarray:
        n = self.model.nq
        if (type(x) is np.ndarray and x.shape == (n,) and x.dtype == np.float64
                and all(map(math.isfinite, x.tolist()))):
            return x.copy()   # the common case, checked on floats
        try:
            v = np.array(x, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{what}: expected {n} numbers, got {x!r}") from None
        if v.shape != (n,):
            raise ValueError(f"{what}: expected shape ({n},), got {v.shape}")
        values = v.tolist()
        if not all(map(math.isfinite, values)):
            bad = [i for i, x in enumerate(values) if not math.isfinite(x)]
            raise ValueError(f"{what}: non-finite value at joint index {bad}")
        return v

    @property
    def target_velocity(self) -> np.ndarray:
        return np.array(self._qdot_target)

    def reset(self, q, qdot=None) -> None:
        """Teleport: only for realign (leader := follower) and start-up. Target follows q."""
        qv = self._vector(q, "reset q")
        qd = None if qdot is None else self._vector(qdot, "reset qdot")
        self._dyn.reset(qv, qd)
        self._keep_target(qv.copy())
        self._remainder_s = 0.0

    def set_target(self, q_target, qdot_target=None) -> None:
        """New joint target (clipped into the model's margin-reduced limits, off the stops) and
        its velocity feed-forward, rad/s (None: a target at rest)."""
        q = self.model.clip(self._vector(q_target, "virtual arm target"))
        v = None if qdot_target is None else self._vector(qdot_target, "virtual arm target velocity")
        self._keep_target(q, v)

    def _keep_target(self, q: np.ndarray, qdot: np.ndarray | None = None) -> None:
        self._target = q
        if qdot is None or not any(qdot.tolist()):
            self._qdot_target = [0.0] * len(self._lead_s)
            self._target_list = q.tolist()
            return
        self._qdot_target = qdot.tolist()
        led = [t + lead * v for t, lead, v in zip(q.tolist(), self._lead_s, self._qdot_target)]
        self._target_list = self.model.clip(np.array(led)).tolist()

    def step(self, elapsed_s: float) -> None:
        """Advance by the measured frame time in fixed substeps; the fraction left over is kept."""
        if not math.isfinite(elapsed_s) or elapsed_s < 0:
            raise ValueError(f"elapsed_s must be finite and >= 0, got {elapsed_s!r}")
        if elapsed_s > MAX_ELAPSED_S:
            elapsed_s = MAX_ELAPSED_S
            self.clamped_steps += 1
        budget = self._remainder_s + elapsed_s
        dt = self.substep_s
        n = int(budget / dt + 1e-9)
        self._remainder_s = max(0.0, budget - n * dt)
        self._dyn.step_pd(self._target_list, self._kp_list, self._kd_list, dt, n)
        self.substeps += n
        self.sim_time_s += n * dt

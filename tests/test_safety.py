"""SafetyGate: thresholds at their boundaries, latching until realign, malformed inputs."""

import numpy as np
import pytest
from ar_puppeteer.core.config import Thresholds, load_robot
from ar_puppeteer.core.safety import (
    UNTIL_REALIGN,
    WAITING,
    GateDecision,
    SafetyGate,
    validate_joint_vector,
)

N = 7
NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))


@pytest.fixture(scope="module")
def thresholds() -> Thresholds:
    thr = load_robot("panda").thresholds
    # The boundaries below are written against the shipped values.
    assert thr.divergence_rad == 0.2
    assert thr.follower_timeout_s == 0.25
    assert thr.virtual_joint_speed_max_rad_s == 1.0
    return thr


Q = np.array([0.0, -0.785398, 0.0, -2.35619, 0.0, 1.5707, 0.785398])
STILL = np.zeros(N)


def unlocked_gate(thresholds) -> SafetyGate:
    """A gate that has seen follower state and been realigned: streaming."""
    gate = SafetyGate(thresholds, N, joint_names=NAMES)
    gate.check(0.0, Q, STILL, Q, 0.0)
    gate.request_realign()
    d = gate.check(0.01, Q, STILL, Q, 0.01)
    assert not d.locked and d.reasons == ()
    return gate


def offset(j: int, by: float) -> np.ndarray:
    q = Q.copy()
    q[j] += by
    return q


def test_starts_locked_waiting_for_follower(thresholds):
    gate = SafetyGate(thresholds, N)
    assert gate.locked and gate.reasons == (WAITING,)
    d = gate.check(1.0, Q, STILL, None, None)
    assert isinstance(d, GateDecision)
    assert d.locked and d.reasons == ("waiting for follower state",)
    assert d.divergence_rad is None
    # A realign before any follower state is used up by the failing check.
    gate.request_realign()
    assert gate.check(1.1, Q, STILL, None, None).locked
    assert not gate.realign_pending
    # First follower state: conditions pass but the gate stays latched until a realign.
    d = gate.check(1.2, Q, STILL, Q, 1.2)
    assert d.locked and d.reasons == (WAITING, UNTIL_REALIGN)
    gate.request_realign()
    d = gate.check(1.3, Q, STILL, Q, 1.3)
    assert not d.locked and d.reasons == ()
    np.testing.assert_array_equal(d.divergence_rad, np.zeros(N))


@pytest.mark.parametrize("joint", range(N))
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_divergence_boundary(thresholds, joint, sign):
    gate = unlocked_gate(thresholds)
    d = gate.check(0.02, Q, STILL, offset(joint, sign * 0.199), 0.02)
    assert not d.locked
    assert d.divergence_rad[joint] == pytest.approx(0.199)
    d = gate.check(0.03, Q, STILL, offset(joint, sign * 0.201), 0.03)
    assert d.locked
    assert d.reasons == (f"panda_joint{joint + 1} diverged 0.201 rad > 0.200 rad",)
    assert gate.reason_counts["divergence"] == 1


def test_divergence_names_every_joint(thresholds):
    gate = unlocked_gate(thresholds)
    follower = Q + np.array([0.0, 0.0, 0.0, 0.31, 0.0, -0.25, 0.0])
    d = gate.check(0.02, Q, STILL, follower, 0.02)
    assert d.reasons == ("panda_joint4 diverged 0.310 rad > 0.200 rad",
                         "panda_joint6 diverged 0.250 rad > 0.200 rad")


def test_unnamed_joints_use_indices(thresholds):
    gate = SafetyGate(thresholds, N)
    d = gate.check(0.0, Q, STILL, offset(3, 0.3), 0.0)
    assert d.reasons == ("joint 3 diverged 0.300 rad > 0.200 rad",)


def test_follower_timeout_boundary(thresholds):
    gate = unlocked_gate(thresholds)
    assert not gate.check(10.249, Q, STILL, Q, 10.0).locked
    d = gate.check(10.251, Q, STILL, Q, 10.0)
    assert d.locked
    assert d.reasons == ("no follower state for 0.251 s > 0.250 s",)
    assert gate.reason_counts["follower_timeout"] == 1


def test_follower_state_lost_after_streaming_waits(thresholds):
    gate = unlocked_gate(thresholds)
    d = gate.check(0.05, Q, STILL, None, None)
    assert d.locked and d.reasons == (WAITING,)
    assert gate.reason_counts["waiting_for_follower"] == 1


def test_stamp_far_in_the_future_locks(thresholds):
    gate = unlocked_gate(thresholds)
    assert not gate.check(5.0, Q, STILL, Q, 5.1).locked   # small skew is fine
    d = gate.check(5.0, Q, STILL, Q, 6.0)
    assert d.locked and "in the future" in d.reasons[0]


def test_virtual_speed_locks(thresholds):
    gate = unlocked_gate(thresholds)
    qdot = np.zeros(N)
    qdot[1] = 0.999
    assert not gate.check(0.02, Q, qdot, Q, 0.02).locked
    qdot[1] = -1.2
    d = gate.check(0.03, Q, qdot, Q, 0.03)
    assert d.locked
    assert d.reasons == ("panda_joint2 virtual speed 1.200 rad/s > 1.000 rad/s",)
    assert gate.reason_counts["virtual_speed"] == 1


def test_lock_latches_until_realign(thresholds):
    gate = unlocked_gate(thresholds)
    assert gate.check(0.02, Q, STILL, offset(2, 0.3), 0.02).locked
    # The follower catches up: the condition is gone, the lock is not.
    for k in range(5):
        d = gate.check(0.03 + k * 0.01, Q, STILL, Q, 0.03 + k * 0.01)
        assert d.locked
        assert d.reasons == ("panda_joint3 diverged 0.300 rad > 0.200 rad", UNTIL_REALIGN)
    gate.request_realign()
    assert gate.realign_pending
    d = gate.check(0.1, Q, STILL, Q, 0.1)
    assert not d.locked and d.reasons == ()
    assert not gate.realign_pending
    assert gate.lock_events == 1 and gate.unlock_events == 2


def test_realign_while_still_diverged_stays_locked(thresholds):
    gate = unlocked_gate(thresholds)
    gate.check(0.02, Q, STILL, offset(0, 0.5), 0.02)
    gate.request_realign()
    d = gate.check(0.03, Q, STILL, offset(0, 0.5), 0.03)
    assert d.locked and d.reasons == ("panda_joint1 diverged 0.500 rad > 0.200 rad",)
    # The failed check used the request up: passing afterwards still needs a new realign.
    assert not gate.realign_pending
    assert gate.check(0.04, Q, STILL, Q, 0.04).locked
    gate.request_realign()
    assert not gate.check(0.05, Q, STILL, Q, 0.05).locked


def test_several_reasons_at_once(thresholds):
    gate = unlocked_gate(thresholds)
    qdot = np.full(N, 2.0)
    d = gate.check(1.0, Q, qdot, offset(4, 0.4), 0.5)
    assert d.locked
    assert d.reasons[0] == "no follower state for 0.500 s > 0.250 s"
    assert d.reasons[1] == "panda_joint5 diverged 0.400 rad > 0.200 rad"
    assert len([r for r in d.reasons if "virtual speed" in r]) == N
    assert gate.reason_counts["follower_timeout"] == gate.reason_counts["divergence"] == 1
    assert gate.reason_counts["virtual_speed"] == 1  # counted per check, not per joint


BAD_VECTORS = {
    "nan": np.array([0.0, np.nan, 0, 0, 0, 0, 0]),
    "inf": np.array([0.0, 0, 0, 0, 0, 0, -np.inf]),
    "short": np.zeros(6),
    "long": np.zeros(8),
    "matrix": np.zeros((7, 1)),
    "text": "0,0,0,0,0,0,0",
    "object": object(),
    "none": None,
}


@pytest.mark.parametrize("slot", ["leader_q", "leader_qdot", "follower_q"])
@pytest.mark.parametrize("bad", BAD_VECTORS.values(), ids=BAD_VECTORS.keys())
def test_bad_vectors_lock_without_raising(thresholds, slot, bad):
    gate = unlocked_gate(thresholds)
    args = {"leader_q": Q, "leader_qdot": STILL, "follower_q": Q}
    args[slot] = bad
    d = gate.check(0.02, args["leader_q"], args["leader_qdot"], args["follower_q"], 0.02)
    assert d.locked
    if slot == "follower_q" and bad is None:
        assert d.reasons == (WAITING,)
    else:
        prefix = {"leader_q": "leader q: ", "leader_qdot": "leader qdot: ",
                  "follower_q": "follower q: "}[slot]
        assert len(d.reasons) == 1 and d.reasons[0].startswith(prefix)
        category = "invalid_follower" if slot == "follower_q" else "invalid_leader"
        assert gate.reason_counts[category] == 1
    # The gate keeps working afterwards.
    gate.request_realign()
    assert not gate.check(0.03, Q, STILL, Q, 0.03).locked


@pytest.mark.parametrize("now, stamp, reason", [
    (float("nan"), 0.0, "clock now_s is not a finite number"),
    ("later", 0.0, "clock now_s is not a finite number"),
    (0.0, float("inf"), "follower stamp is not a finite number"),
    (0.0, "x", "follower stamp is not a finite number"),
])
def test_bad_times_lock_without_raising(thresholds, now, stamp, reason):
    gate = unlocked_gate(thresholds)
    d = gate.check(now, Q, STILL, Q, stamp)
    assert d.locked and any(r.startswith(reason) for r in d.reasons)


def test_joint_names_length_checked(thresholds):
    with pytest.raises(ValueError, match="expected 7 names"):
        SafetyGate(thresholds, N, joint_names=NAMES[:6])


LO = np.full(N, -1.0)
HI = np.full(N, 1.0)


@pytest.mark.parametrize("x, kwargs, expected", [
    (np.zeros(N), {}, None),
    (np.zeros(N), {"q_min": LO, "q_max": HI}, None),
    (HI.copy(), {"q_min": LO, "q_max": HI}, None),                    # limits are inclusive
    (None, {}, "missing (expected 7 numbers)"),
    (object(), {}, "not a numeric vector (got object)"),
    (np.zeros(6), {}, "expected shape (7,), got (6,)"),
    (np.zeros((1, 7)), {}, "expected shape (7,), got (1, 7)"),
    (3.0, {}, "expected shape (7,), got ()"),
    (np.array([0, 0, np.nan, 0, 0, 0, np.inf]), {},
     "non-finite value at joint 2 (nan), joint 6 (inf)"),
    (np.array([0, 0, 0, -1.5, 0, 0, 0]), {"q_min": LO, "q_max": HI},
     "joint 3 = -1.5000 rad below limit -1.0000 rad"),
    (np.array([0, 1.25, 0, 0, 0, 0, 0]), {"q_min": LO, "q_max": HI},
     "joint 1 = 1.2500 rad above limit 1.0000 rad"),
    (np.array([-2.0, 0, 0, 0, 0, 0, 2.0]), {"q_min": LO, "q_max": HI},
     "joint 0 = -2.0000 rad below limit -1.0000 rad; joint 6 = 2.0000 rad above limit 1.0000 rad"),
    (np.array([0, 0, 0, 0, 0, 0, 2.0]), {"q_max": HI, "names": NAMES},
     "joint 6 (panda_joint7) = 2.0000 rad above limit 1.0000 rad"),
    ([0, 0, 0, 0, 0, 0, 0], {}, None),                                 # lists are fine
])
def test_validate_joint_vector(x, kwargs, expected):
    assert validate_joint_vector(x, N, **kwargs) == expected

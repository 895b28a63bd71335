"""Safety checks of the leader: the latching gate and the small checks it composes.

`gate.py` (SafetyGate), `divergence.py`, `staleness.py`, `speeds.py` (virtual-arm speed and the
IK result's `check_velocity`), `vectors.py` (joint vectors from untrusted places).
"""

from ar_puppeteer.core.safety.gate import (  # noqa: F401
    CATEGORIES,
    UNTIL_REALIGN,
    WAITING,
    GateDecision,
    SafetyGate,
)
from ar_puppeteer.core.safety.speeds import VelocityCheck, check_velocity  # noqa: F401
from ar_puppeteer.core.safety.vectors import validate_joint_vector  # noqa: F401

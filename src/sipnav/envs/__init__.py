"""SIP navigation as a Gymnasium environment (``sipnav/SipNav-v0``) and sipnav's controller as a policy on it.

Importing this package registers ``sipnav/SipNav-v0`` with Gymnasium, so
``gymnasium.make("sipnav/SipNav-v0")`` works after ``import sipnav.envs`` (or, without
the import, ``gymnasium.make("sipnav.envs:sipnav/SipNav-v0")``). Keyword arguments of
``make`` go to :class:`SipNavEnv`.
"""

from .command import SLOT_OF_AXIS, TwistCommandController
from .policy import ReferenceScore, SipNavPolicy, reference_score
from .sipnav_env import CLASSES, HUMANS, RewardWeights, SipNavEnv

__all__ = [
    "CLASSES",
    "ENV_ID",
    "HUMANS",
    "SLOT_OF_AXIS",
    "ReferenceScore",
    "RewardWeights",
    "SipNavEnv",
    "SipNavPolicy",
    "TwistCommandController",
    "reference_score",
    "register_envs",
]

#: The environment's Gymnasium id.
ENV_ID = "sipnav/SipNav-v0"


def register_envs() -> None:
    """Register :data:`ENV_ID` with Gymnasium (once; called at import)."""
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="sipnav.envs.sipnav_env:SipNavEnv")


register_envs()

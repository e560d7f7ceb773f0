"""Safety: the supervisor state machine and the audited fault campaign."""

from .campaign import CAMPAIGN_SUBJECTS, Auditor, EpisodeConfig, run_campaign, run_episode, summarise_campaign
from .supervisor import State, Supervisor, SupervisorLimits, Transition

__all__ = [
    "CAMPAIGN_SUBJECTS",
    "Auditor",
    "EpisodeConfig",
    "State",
    "Supervisor",
    "SupervisorLimits",
    "Transition",
    "run_campaign",
    "run_episode",
    "summarise_campaign",
]

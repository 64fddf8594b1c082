"""The tensordict keys every module reads and writes, declared once (like TorchRL's ``_AcceptedKeys``).

Example:
    >>> from cocktail.keys import KEYS
    >>> KEYS.observation, KEYS.expert_u
    ('observation', 'expert_u')
"""

from dataclasses import dataclass


@dataclass(frozen=True)
class Keys:
    state: str = "state"  # the true plant state
    observation: str = "observation"  # what a controller reads; attacks perturb only this
    action: str = "action"  # the policy's output (u for a controller, the weights for a mixing policy)
    u: str = "u"  # the control the plant applied, clipped to U
    expert_u: str = "expert_u"  # every expert's control, [B, n_experts, m]
    safe: str = "safe"  # the state is inside X
    step_count: str = "step_count"


KEYS = Keys()

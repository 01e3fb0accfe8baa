"""formation: distributed, scalable leader–follower formation control of UGVs on TorchRL.

The public surface::

    from formation import Formation, FormationEnv
    env = FormationEnv(formation="paper-9", num_envs=64, seed=0)
"""

from formation.config import EnvConfig
from formation.sim.env import FormationEnv
from formation.sim.events import Event
from formation.sim.layouts import evaluation_bank
from formation.tree import LEFT, RIGHT, Follower, Formation, FormationError

__all__ = [
    "EnvConfig",
    "Event",
    "Follower",
    "Formation",
    "FormationEnv",
    "FormationError",
    "LEFT",
    "RIGHT",
    "evaluation_bank",
]

__version__ = "0.2.0"

"""The corridor POMDP (paper 4.1) as a brax Env (`corridor`), its reward (`rewards`), a
scripted expert that plans through any layout (`expert`), one rollout of a batch of
episodes under a policy (`rollout`), and environments by name (`registry`: `make`,
`registered`). Built on `jaxuav.sim`; knows nothing of the agents."""

from jaxuav.envs.corridor import AutoReset, CorridorEnv, EnvConfig, ForBrax
from jaxuav.envs.registry import make, registered

__all__ = ["AutoReset", "CorridorEnv", "EnvConfig", "ForBrax", "make", "registered"]

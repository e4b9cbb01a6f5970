"""The corridor POMDP (paper 4.1) as a brax Env (`corridor`), its reward (`rewards`), a
scripted expert that plans through any layout (`expert`), and one rollout of a batch of
episodes under a policy (`rollout`). Built on `jaxuav.sim`; knows nothing of the agents."""

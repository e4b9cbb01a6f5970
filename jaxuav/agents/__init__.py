"""The agents: the gated Transformer-XL (`gtrxl`), the actor and twin critics of GTrXL-SAC and
the MLP baselines (`networks`), SAC's losses and update (`sac`), and acting from actor
parameters (`policy`). Pure functions of parameters and arrays; no environment inside."""

"""Simulation, with no learning in it: corridor scenes compiled into MJX (`scene`), the
quadrotor (`quadrotor`), its PID cascade (`control`), one decision of flight (`flight`), the
fused ray-cast depth camera (`camera`) and the signed distances they share (`geometry`)."""

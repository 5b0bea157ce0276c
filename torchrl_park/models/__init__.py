"""World models: the structured baseline, residual networks, the physics prior, ensembles, the
exact car models, interval arithmetic, training noise, fitting and checkpoints.

Depends on ``envs`` (the car's parameters) and the root modules only; nothing here plans."""

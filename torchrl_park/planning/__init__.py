"""Planning: rollouts of a model set, the cost, the lattice cost-to-go, box geometry, the CEM
optimiser with named objectives (nominal, worst case, interval lower bound) and DROP.

Depends on ``models`` and ``envs``; nothing here evaluates or reports."""

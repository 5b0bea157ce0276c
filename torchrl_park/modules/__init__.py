"""TensorDict modules: world models, ensembles, noise, costs and planners."""

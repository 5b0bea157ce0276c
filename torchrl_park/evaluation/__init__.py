"""Evaluation: seeded episodes, metrics with Wilson intervals, the dynamics-mismatch suite, the
method catalogue and the experiment builder it shares with the main recipe, and the job runner.

The top room: it may import every other one; ``viz`` imports it, never the reverse."""

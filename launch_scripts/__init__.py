"""Command-line entry points: agents, simulator, launcher, evaluations and benchmarks."""

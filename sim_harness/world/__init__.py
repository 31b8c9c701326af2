"""The simulated world: propagation, drone sources, scenes, trajectories, `simulate_session`,
the benchmark definitions and `cuas sim`. Imports adapters only."""

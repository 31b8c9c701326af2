"""The simulated world: propagation, drone sources, scenes, trajectories, `simulate_session`,
site layouts and `simulate_site`, the benchmark definitions and `cuas sim`. Imports
adapters only."""

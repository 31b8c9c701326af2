"""Evaluation: replay, `cuas eval`, `cuas report`, figures, metrics (the paper's Table I),
baselines, the demo, the end-to-end harness, spectrograms and the oracle policy (it needs the
truth, so it is evaluation only). Imports sim_harness.world, gcs_plugin and adapters."""

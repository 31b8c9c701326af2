"""The per-step loop: ring buffer, window policy (W bounds, h(.), registry), runtime policies,
tracker and the chunk-driven pipeline. Imports gcs_plugin.acoustic, gcs_plugin.types, adapters."""

"""The acoustic front-end: AACS probe cues, the localizers (classical, ONNX) and their registry,
range calibration, reflection ranging and the reflector survey. Imports gcs_plugin.types and
adapters only."""

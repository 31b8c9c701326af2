"""gcs_plugin package."""

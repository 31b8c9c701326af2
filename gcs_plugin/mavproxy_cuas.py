"""The documented `module load gcs_plugin.mavproxy_cuas` path (gcs_plugin.app.mavproxy_cuas)."""
from gcs_plugin.app.mavproxy_cuas import CuasModule, init  # noqa: F401

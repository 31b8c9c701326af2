"""The application: site.toml config, exposure checks, the live runner (`cuas run`), the
MAVProxy module, the recorder and the `cuas` command modules (cli_*). Imports every lower
gcs_plugin layer."""

"""The top of the house: the `cuas` dispatcher (cuas.cli) and the bench suite table
(cuas.bench). Imports every package; no package imports it."""

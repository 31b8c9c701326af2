"""`cuas view`: the operator's web page (server.py; the page itself in static/)."""

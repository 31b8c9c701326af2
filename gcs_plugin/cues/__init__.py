"""Cue outputs of a track: the CueSink interface, geodesy, target ids, SBS-1, the track
publisher/stream, the ADSB map, tracks.csv; MAVLink in gcs_plugin.cues.mavlink. Imports
gcs_plugin.loop and below."""

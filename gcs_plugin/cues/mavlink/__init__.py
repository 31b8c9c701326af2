"""MAVLink cues: the sink, link (UDP, signing, tlog), [mavlink] config, units, gimbal,
interceptor and routing."""

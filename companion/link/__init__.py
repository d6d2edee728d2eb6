"""The MAVLink link: URLs, sockets, the one codec, signing, telemetry logs (.tlog) and the vehicle's clock."""

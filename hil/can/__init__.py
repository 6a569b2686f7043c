"""The CAN side: buses and transports, namespaces, the CANopen schedule and codecs, bus load, decoding."""

"""Telemetry: the batch codec, Zenoh sessions and publisher, the logger, reports, the monitor."""

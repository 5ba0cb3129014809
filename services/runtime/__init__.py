"""The robot service's parts: the service, its command seam, tick loop, link supervision, telemetry."""

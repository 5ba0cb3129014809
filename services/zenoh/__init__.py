"""Zenoh: the service's bridge (inbound and outbound halves), session configuration, routers and meshes."""

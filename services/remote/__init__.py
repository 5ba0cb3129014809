"""The remote side: the Zenoh client the CLI and the SDK use, motion commands, the live view, the fleet."""

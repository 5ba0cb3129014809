"""ARCOS wire protocol: framing, commands, robot packets, units (pure, no I/O)."""

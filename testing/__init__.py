"""pytest plugin (see plugin.py)."""

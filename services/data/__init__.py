"""Data: recording (MCAP/JSONL), replay, the black box, the Foxglove view."""

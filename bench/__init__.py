"""Benchmarks: one script per topic (`bench/bench_<topic>.py`) plus the report builder (`python -m bench`)."""

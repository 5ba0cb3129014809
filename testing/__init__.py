"""p3dx-rt's pytest plugin (`plugin.py`, registered as `p3dx` through the `pytest11` entry point) and
its parts (`harness.py`): fixtures for a lab's own hardware-in-the-loop tests. See docs/testing.md.

Why a package of its own (repository folder `testing/`, installed as `p3dx_rt.testing`): it needs
pytest, the service and the SDK, so it sits above all of them in the import layers."""

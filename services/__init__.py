"""Composition: the robot service, the Zenoh bridge, the CLI.

Installed as `p3dx_rt.services`; depends on `p3dx_rt.drivers` and `p3dx_rt`.
"""

"""Bytes <-> robot: transports chosen by port URL, the async ARCOS client, the fake robot.

Installed as `p3dx_rt.drivers`; depends only on the pure core `p3dx_rt`.
"""

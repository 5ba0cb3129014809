"""p3dx-rt: real-time driver service for the Pioneer 3-DX.

`p3dx_rt` is the pure core (codec, units, model, controller, safety rules): no sockets, no
serial, no Zenoh, and time is always passed in. `p3dx_rt.drivers` (repo folder `drivers/`)
turns bytes into a robot; `p3dx_rt.services` (repo folder `services/`) composes the service.
"""

__version__ = "0.1.0"

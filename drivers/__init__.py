"""Device drivers: bytes <-> typed values, one module or subpackage per device.

Each driver is split into a pure, synchronous codec (bytes in, values out, and
back) and an async transport that does I/O, reconnection and timeouts only.
``drivers.sim`` is the simulated car, whose devices speak the same protocols.
Drivers may import ``control.messages`` and nothing else from the project.
"""

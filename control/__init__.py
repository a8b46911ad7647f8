"""The algorithms: scan filtering, wall fit, wall follower and safety controller.

Pure code: numpy in, numbers out. No I/O, no clock reads (time is always an
argument), and no imports from ``drivers`` or ``firmware_host``.
``control.messages`` is the one leaf module every package may import.
"""

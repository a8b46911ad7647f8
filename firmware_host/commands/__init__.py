"""The ``racecar`` subcommands, one module each.

Each module defines ``add_arguments(parser)`` and ``run(args) -> int`` and keeps
its heavy imports inside ``run``; ``firmware_host.cli`` registers them.
"""

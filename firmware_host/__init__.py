"""The racecar process: config, wiring, tasks, arbiter, supervision and the CLI."""

__version__ = "0.1.0"

"""``racecar bench``: latency, throughput and CPU figures, each against a baseline in the same run.

One module per measurement family:

- :mod:`~firmware_host.bench.decode`: Velodyne packets -> 2-D scans through the project's
  assembler, batched and one packet at a time, and velodyne-decoder on the same packets;
- :mod:`~firmware_host.bench.latency`: the runtime in this process against the simulated
  car in another (scan -> VESC frame in-process, the HIL path lidar -> VESC over loopback
  and pty, data age, the output loop's lateness; recording on and off);
- :mod:`~firmware_host.bench.process`: the runtime as its own process (``racecar run``)
  against ``racecar simcar``: CPU of one core at single and dual return, peak RSS, and the
  machine's description;
- :mod:`~firmware_host.bench.vesc`: VESC frame encode and unframe cost per operation;
- :mod:`~firmware_host.bench.report`: the goals, the table and the JSON document;
- :mod:`~firmware_host.bench.simside`: the simulated car with timing hooks (a process).
"""

"""Recording, live view and replay: MCAP files and Foxglove instead of rosbag and RViz.

- ``channels``: the channel set, the MCAP ``Recorder`` (rotating, flushed on every exit);
- ``live_view``: the Foxglove WebSocket server on the same channels;
- ``reader``: reading recordings back;
- ``replay``: the control stack run offline on recorded or captured sensor data.

foxglove-sdk and mcap come with the ``viz`` extra; these modules import without it.
"""

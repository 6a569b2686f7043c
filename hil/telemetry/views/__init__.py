"""Live views of a run in browser tools (`hil view`): Rerun's web viewer and a Foxglove WebSocket
server, fed from the run's Zenoh hub (or from a finished recording), decimated by min/max binning.

decimate.py      the min/max binning (pure numpy)
pipeline.py      hub subscription through RingChannels, recording replay, event placement, sinks
rerun_view.py    the Rerun sink: entities, blueprint, gRPC server and web viewer on loopback
foxglove_view.py the Foxglove sink: JSON-schema channels, same topics and fields as the recording
"""

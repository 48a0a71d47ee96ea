"""The Python client of the CLARE service, for a robot's computer: typed HTTP wrappers, the act
connection (kept-alive HTTP or a websocket) and the robot-side chunk runner. It needs numpy, httpx,
msgpack and websockets, and nothing of the server."""

from clare_client.http import ActResult, ClareClient, ClientError, StageFailedError
from clare_client.runner import ActionChunkRunner, LatencyStats

__all__ = ["ActResult", "ActionChunkRunner", "ClareClient", "ClientError", "LatencyStats", "StageFailedError"]

"""The Python client of the CLARE service: typed HTTP wrappers and the robot-side chunk runner."""

from service.client.http import ActResult, ClareClient, ClientError, StageFailedError
from service.client.runner import ActionChunkRunner, LatencyStats

__all__ = ["ActResult", "ActionChunkRunner", "ClareClient", "ClientError", "LatencyStats", "StageFailedError"]

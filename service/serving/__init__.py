"""The act path: an observation decoded, its policy's version found in memory, the request batched
with others for one model call, the chunk and its timing answered, and the recent calls kept for the
dashboard; the act routes (POST and websocket) and the fast path that serves the POST."""

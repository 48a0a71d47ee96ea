"""Offscreen camera rendering tuned for speed: small images, no shadows, reflections or multisampling."""

from __future__ import annotations

from typing import Any

import numpy as np

# Meta-World's corner cameras are defined with their up axis pointing down (a leftover of mujoco-py's
# bottom-up frame buffers), so their frames are turned right side up by a half turn.
UPSIDE_DOWN_CAMERAS = frozenset({"corner", "corner2", "corner3", "corner4"})


class CameraRenderer:
    """Renders named cameras of one MuJoCo model at one size.

    Shadows, reflections, the skybox and offscreen multisampling cost most of a small frame's render
    time and carry nothing a low-resolution policy can use, so they are switched off.
    """

    def __init__(self, model: Any, height: int, width: int) -> None:
        import mujoco

        model.vis.quality.offsamples = 0
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
        self._renderer = mujoco.Renderer(model, height=height, width=width)
        flags = self._renderer.scene.flags
        for flag in (
            mujoco.mjtRndFlag.mjRND_SHADOW,
            mujoco.mjtRndFlag.mjRND_REFLECTION,
            mujoco.mjtRndFlag.mjRND_SKYBOX,
        ):
            flags[flag] = 0

    def render(self, data: Any, camera: str) -> np.ndarray:
        """One (H, W, 3) uint8 frame of ``camera`` for the current simulation state, right side up."""
        self._renderer.update_scene(data, camera=camera)
        frame = self._renderer.render()
        if camera in UPSIDE_DOWN_CAMERAS:
            frame = frame[::-1, ::-1]
        return np.ascontiguousarray(frame, dtype=np.uint8)

    def close(self) -> None:
        self._renderer.close()

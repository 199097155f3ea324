"""Fast offscreen rendering of a MuJoCo model at a small resolution.

Headless EGL on a CPU-only machine runs Mesa's software rasteriser, where shadow maps, planar
reflections, multisampling and an oversized offscreen buffer dominate the cost of a 64x64 frame.
`FrameRenderer` turns all four off (antialiasing is opt-in), which is what makes thousands of renders per
re-plan affordable. Every renderer is closed at interpreter exit, before EGL itself is torn down.
"""

from __future__ import annotations

import atexit
import weakref

import mujoco
import numpy as np

from ghvae.errors import GhvaeError

_LIVE: weakref.WeakSet[FrameRenderer] = weakref.WeakSet()
_EXIT_HOOK = False


def camera_names(model: mujoco.MjModel) -> list[str]:
    return [model.camera(i).name for i in range(model.ncam)]


def resolve_camera(model: mujoco.MjModel, camera: str | int | None, default: str | None = None) -> int:
    """Camera id for a name, an id, or None (the default name, else camera 0); -1 means the free camera."""
    names = camera_names(model)
    if camera is None:
        camera = default if default is not None else (names[0] if names else -1)
    if isinstance(camera, int):
        if -1 <= camera < model.ncam:
            return camera
        raise GhvaeError(f"camera id {camera} out of range: this model has {model.ncam} cameras {names}")
    if camera in ("free", ""):
        return -1
    if camera not in names:
        raise GhvaeError(f"camera {camera!r} not in this model; choose one of {names} (or 'free')")
    return names.index(camera)


class FrameRenderer:
    """Renders uint8 [H, W, 3] frames of one camera; world-up is kept up (see `upright`)."""

    def __init__(
        self,
        model: mujoco.MjModel,
        *,
        height: int,
        width: int,
        camera: int,
        antialias: bool = False,
        upright: bool = True,
    ) -> None:
        # These model fields are read when the GL context is created, so set them first.
        model.vis.quality.shadowsize = 0
        if model.nlight:
            model.light_castshadow[:] = 0
        model.vis.quality.offsamples = 4 if antialias else 0
        model.vis.global_.offwidth = width
        model.vis.global_.offheight = height
        self.model, self.height, self.width, self.camera = model, height, width, camera
        self.upright = upright
        self._renderer: mujoco.Renderer | None = mujoco.Renderer(model, height=height, width=width)
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._option = mujoco.MjvOption()
        _LIVE.add(self)
        _register_exit_hook()

    def render(self, data: mujoco.MjData) -> np.ndarray:
        if self._renderer is None:
            raise GhvaeError("this renderer was closed; make a new environment to render again")
        self._renderer.update_scene(data, camera=self.camera, scene_option=self._option)
        image = self._renderer.render()
        if self.upright and self.camera >= 0 and data.cam_xmat[self.camera][7] < -1e-6:
            # The camera's image-up axis points below the horizon (Meta-World's corner cameras): turning
            # the image by 180 degrees is the same view with world-up up, not a mirror image.
            image = image[::-1, ::-1]
        return np.ascontiguousarray(image)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        _LIVE.discard(self)


def _close_all() -> None:
    for renderer in list(_LIVE):
        renderer.close()


def _register_exit_hook() -> None:
    """Register after the first GL context exists: MuJoCo's EGL module registers `eglTerminate` then,
    and exit hooks run last-in first-out, so ours must come later to close the contexts before it."""
    global _EXIT_HOOK
    if not _EXIT_HOOK:
        atexit.register(_close_all)
        _EXIT_HOOK = True

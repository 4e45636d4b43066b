"""Offscreen rendering that keeps one OpenGL context for an env's whole life.

``mujoco.Renderer`` creates a GL context per model, and the first frame of a fresh context
costs ~50 ms on Mesa's CPU rasteriser (shader compilation). Scenes are recompiled every reset,
so this renderer keeps the context and only swaps the per-model ``MjrContext``. Use an env (and
its renderer) from one thread at a time.
"""

from __future__ import annotations

import importlib
import os
from typing import Any

import mujoco
import numpy as np


def _gl_context_class() -> Any:
    """The GL context class for ``$MUJOCO_GL`` (default ``egl``), even if mujoco was imported
    before ata_sim set the variable (mujoco then picked GLFW, which needs a display)."""
    backend = os.environ.get("MUJOCO_GL", "egl").lower()
    if backend in ("egl", "osmesa"):
        return importlib.import_module(f"mujoco.{backend}").GLContext
    if mujoco.GLContext is None:
        raise RuntimeError(f"MUJOCO_GL={backend!r}: no OpenGL context available; use MUJOCO_GL=egl")
    return mujoco.GLContext


class OffscreenRenderer:
    """Renders named cameras of the current model into (H, W, 3) uint8 arrays, top row first."""

    def __init__(self, width: int, height: int) -> None:
        self.width = width
        self.height = height
        self._gl = _gl_context_class()(width, height)
        self._gl.make_current()
        self._con: mujoco.MjrContext | None = None
        self._scene: mujoco.MjvScene | None = None
        self._model: mujoco.MjModel | None = None
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, width, height)

    def set_model(self, model: mujoco.MjModel) -> None:
        """Prepare for a (new) model; call after every recompile."""
        if model.vis.global_.offwidth < self.width or model.vis.global_.offheight < self.height:
            raise ValueError(f"image_size: the model's offscreen buffer is smaller than {self.width}x{self.height}")
        self._gl.make_current()
        if self._con is not None:
            self._con.free()
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_50.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._con)
        self._scene = mujoco.MjvScene(model, maxgeom=max(100, 4 * model.ngeom))
        self._model = model

    def render(self, data: mujoco.MjData, camera_id: int, segmentation: bool = False) -> np.ndarray:
        """One frame of camera ``camera_id``.

        With ``segmentation`` the frame is instead (H, W) int32 geom ids (-1 where no geom),
        unlit and exact, for tests and masks.
        """
        if self._con is None or self._scene is None or self._model is None:
            raise RuntimeError("render() before set_model()")
        self._gl.make_current()
        self._cam.fixedcamid = camera_id
        mujoco.mjv_updateScene(
            self._model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL.value, self._scene
        )
        flags = self._scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = segmentation
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = segmentation
        mujoco.mjr_render(self._rect, self._scene, self._con)
        img = np.empty((self.height, self.width, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(img, None, self._rect, self._con)
        img = np.flipud(img)
        if not segmentation:
            return img.copy()
        # segment colours encode (objid + 1) in r + 256 g + 65536 b; map to geom ids
        code = img[..., 0].astype(np.int64) + (img[..., 1].astype(np.int64) << 8) + (img[..., 2].astype(np.int64) << 16)
        geom_of = np.full(self._scene.ngeom + 1, -1, dtype=np.int32)
        for i in range(self._scene.ngeom):
            g = self._scene.geoms[i]
            if g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                geom_of[g.segid + 1] = g.objid
        code = np.where((code >= 1) & (code <= self._scene.ngeom), code, 0)
        return geom_of[code]

    def close(self) -> None:
        """Free the GL resources."""
        if self._con is not None:
            self._gl.make_current()
            self._con.free()
            self._con = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None  # type: ignore[assignment]

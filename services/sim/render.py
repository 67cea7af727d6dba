"""Offscreen RGB rendering of the sim's cameras that outlives a reset.

`mujoco.Renderer` binds one model for its life: every reset (a new scene, a new MjModel) meant a
new GL context and a new MjrContext, which uploads every mesh of the FR3 (371k vertices with its
visual meshes) and took 0.15-0.2 s an episode on a CPU renderer, a tenth of a lockstep
demonstration. The tasks add primitives only, so the meshes and textures are the same from one
scene to the next: `CameraRenderer` keeps its GL context for its life and its MjrContext for as
long as the model's render assets stay the same, and makes only the cheap MjvScene per model.
The calls per frame are `mujoco.Renderer`'s (update the scene from a fixed camera, render
offscreen, read the pixels, flip the rows), so the images are the same.

GL contexts belong to the thread that made them: make, use and close one on one thread.
"""

from __future__ import annotations

import mujoco
import numpy as np

MAX_GEOM = 10000  # as mujoco.Renderer


def render_assets(model: mujoco.MjModel) -> tuple:
    """What an MjrContext holds of a model: its offscreen buffer, meshes, textures, height fields,
    skins and flexes (and the shadow clip, from the model's extent, where a light casts shadows).
    Two models with equal assets can share one MjrContext."""
    g, q = model.vis.global_, model.vis.quality
    shadows = bool(model.light_castshadow.any())
    return (
        (g.offwidth, g.offheight, q.offsamples, q.shadowsize, float(model.stat.extent) if shadows else None),
        (model.nmesh, model.nmeshvert, model.nmeshface, model.ntex, model.ntexdata),
        (model.nhfield, model.nskin, model.nflex),
        model.mesh_vert.tobytes(),
        model.mesh_face.tobytes(),
        model.tex_data.tobytes(),
    )


class CameraRenderer:
    """RGB frames (height, width, 3) uint8 of the model's named cameras, drawing `geom_groups`."""

    def __init__(self, width: int, height: int, geom_groups: tuple[int, ...]) -> None:
        self.width, self.height = int(width), int(height)
        self._gl = mujoco.GLContext(self.width, self.height)
        self._gl.make_current()
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:] = 0
        for group in geom_groups:
            self._option.geomgroup[group] = 1
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._model: mujoco.MjModel | None = None
        self._assets: tuple | None = None
        self._context: mujoco.MjrContext | None = None
        self._scene: mujoco.MjvScene | None = None
        self.contexts_made = 0  # MjrContexts made (one per change of the render assets)

    @property
    def scene(self) -> mujoco.MjvScene | None:
        """The scene of the last frame (what it drew)."""
        return self._scene

    def _bind(self, model: mujoco.MjModel) -> None:
        g = model.vis.global_
        if self.width > g.offwidth or self.height > g.offheight:
            raise ValueError(
                f"image {self.width}x{self.height} exceeds the model's offscreen buffer {g.offwidth}x{g.offheight}"
            )
        assets = render_assets(model)
        if self._context is None or assets != self._assets:
            if self._context is not None:
                self._context.free()
            self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)
            self._assets = assets
            self.contexts_made += 1
        self._scene = mujoco.MjvScene(model, maxgeom=MAX_GEOM)
        self._model = model

    def render(self, model: mujoco.MjModel, data: mujoco.MjData, camera: str) -> np.ndarray:
        if self._gl is None:
            raise RuntimeError("render after close")
        self._gl.make_current()
        if model is not self._model:
            self._bind(model)
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA.value, camera)
        if cam_id < 0:
            raise ValueError(f"the model has no camera {camera!r}")
        self._camera.fixedcamid = cam_id
        everything = mujoco.mjtCatBit.mjCAT_ALL.value
        mujoco.mjv_updateScene(model, data, self._option, None, self._camera, everything, self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._context)
        rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(rgb, None, self._rect, self._context)
        return np.flipud(rgb).copy()  # GL's rows run bottom-up

    def close(self) -> None:
        if self._gl is None:
            return
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._context = None
        self._gl.free()
        self._gl = None

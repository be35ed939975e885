"""look: RGB and depth from the head camera (offscreen, headless with MUJOCO_GL=egl), and which objects are in view."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from ..sim import Simulation

CAMERAS = ("head",)
MIN_VISIBLE_PIXELS = 12


@dataclass
class LookResult:
    camera: str
    rgb: np.ndarray          # (H, W, 3) uint8
    depth: np.ndarray        # (H, W) float32, metres along the optical axis
    visible: list[str]       # objects with at least MIN_VISIBLE_PIXELS pixels in the frame, most visible first
    sim_time_s: float


class CameraRig:
    """Renderers for one simulation, made on first use and kept (an EGL context costs tens of milliseconds)."""

    def __init__(self, sim: Simulation) -> None:
        self.sim = sim
        self._renderers: dict[tuple[int, int, str], mujoco.Renderer] = {}

    def _renderer(self, width: int, height: int, mode: str) -> mujoco.Renderer:
        key = (width, height, mode)
        if key not in self._renderers:
            r = mujoco.Renderer(self.sim.model, height=height, width=width)
            # Software rendering (Mesa llvmpipe here) pays for every effect: no shadows, reflections or skybox.
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                         mujoco.mjtRndFlag.mjRND_SKYBOX):
                r.scene.flags[flag] = False
            if mode == "depth":
                r.enable_depth_rendering()
            elif mode == "segmentation":
                r.enable_segmentation_rendering()
            self._renderers[key] = r
        return self._renderers[key]

    def render(self, camera: str, width: int, height: int, segment: bool = True) -> LookResult:
        sim = self.sim
        rgb_r = self._renderer(width, height, "rgb")
        rgb_r.update_scene(sim.data, camera=camera)
        rgb = rgb_r.render().copy()
        depth_r = self._renderer(width, height, "depth")
        depth_r.update_scene(sim.data, camera=camera)
        depth = depth_r.render().astype(np.float32)
        visible: list[str] = []
        if segment:
            seg_r = self._renderer(width, height, "segmentation")
            seg_r.update_scene(sim.data, camera=camera)
            seg = seg_r.render()
            ids = seg[..., 0][seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)]
            counts = np.bincount(ids[ids >= 0], minlength=sim.model.ngeom) if ids.size else np.zeros(0)
            pixels = {n: int(counts[g]) if g < len(counts) else 0 for n, g in sim.object_geom.items()}
            visible = [n for n, c in sorted(pixels.items(), key=lambda kv: -kv[1]) if c >= MIN_VISIBLE_PIXELS]
        return LookResult(camera, rgb, depth, visible, sim.time_s)

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()


def look(rig: CameraRig, camera: str = "head", width: int = 320, height: int = 240) -> LookResult:
    return rig.render(camera, width, height)

"""look: RGB and depth from the head camera (offscreen, headless with MUJOCO_GL=egl), and which objects are in view.

Memory is fixed whatever sizes clients ask for: one OpenGL context per process and one MuJoCo render context per
simulation, whose offscreen framebuffer is sized once to :data:`MAX_WIDTH` x :data:`MAX_HEIGHT`. A frame of any
size up to that is rendered into a viewport of exactly that size (``mjr_render`` with an ``MjrRect``), so the
image is what a ``mujoco.Renderer`` made for that size would give, pixel for pixel.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import mujoco
import numpy as np

from .. import mesh_detail
from ..exceptions import InvalidArgumentError, RenderError
from ..sim import Simulation

CAMERAS = ("head",)
MIN_VISIBLE_PIXELS = 12
#: The largest frame any call may ask for; the offscreen framebuffer is this size.
MAX_WIDTH, MAX_HEIGHT = 1280, 960
MIN_SIZE = 16
_MAX_GEOM = 10000
#: A geom group no visualisation option shows (MuJoCo has groups 0-5; the default option shows 0-2).
_SENSOR_HIDDEN_GROUP = 5


@dataclass
class LookResult:
    camera: str
    rgb: np.ndarray          # (H, W, 3) uint8
    depth: np.ndarray        # (H, W) float32, metres along the optical axis
    visible: list[str]       # objects with at least MIN_VISIBLE_PIXELS pixels in the frame, most visible first
    sim_time_s: float


class _GLContext:
    """One offscreen OpenGL context per rendering thread, made on first use.

    An EGL context costs tens of milliseconds and megabytes to make, and belongs to the thread that made it: every
    :class:`CameraRig` (one per scene) rendering on a thread shares that thread's, so a reset never makes another."""

    _local = threading.local()

    @classmethod
    def current(cls) -> mujoco.GLContext:
        context = getattr(cls._local, "context", None)
        if context is None:
            try:
                context = mujoco.GLContext(MAX_WIDTH, MAX_HEIGHT)
            except Exception as exc:
                raise RenderError(f"offscreen rendering is not available (MUJOCO_GL=egl): {exc}") from exc
            cls._local.context = context
        context.make_current()
        return context


def _check_size(width: int, height: int) -> None:
    for name, v, top in (("width", width, MAX_WIDTH), ("height", height, MAX_HEIGHT)):
        if isinstance(v, bool) or not isinstance(v, int) or not MIN_SIZE <= v <= top:
            raise InvalidArgumentError(f"{name} must be an integer from {MIN_SIZE} to {top}, got {v!r}")


class CameraRig:
    """Renders one simulation's cameras: one MuJoCo render context and scene, and buffers of the largest size,
    all made on first use and reused for every frame."""

    def __init__(self, sim: Simulation) -> None:
        self.sim = sim
        self._context: mujoco.MjrContext | None = None
        self._gl: mujoco.GLContext | None = None
        self._scene: mujoco.MjvScene | None = None
        self._option = mujoco.MjvOption()
        self._perturb = mujoco.MjvPerturb()
        self._camera = mujoco.MjvCamera()
        # Flat buffers of the largest frame; a frame of w x h uses their first w*h pixels, contiguous.
        self._rgb = np.empty(MAX_WIDTH * MAX_HEIGHT * 3, dtype=np.uint8)
        self._hidden: np.ndarray | None = None
        self._shown: np.ndarray | None = None
        self._sensor_context: mujoco.MjrContext | None = None
        self._low_detail: list[mesh_detail.LowDetailMesh] | None = None
        self._depth = np.empty(MAX_WIDTH * MAX_HEIGHT, dtype=np.float32)
        self._closed = False

    def _ensure(self) -> None:
        if self._closed:
            raise RenderError("this camera rig was closed (the scene was reset)")
        gl = _GLContext.current()
        if self._context is not None and self._gl is gl:
            return
        # First frame, or a frame from another thread: a render context lives in the GL context it was made in.
        model = self.sim.model
        # The framebuffer is sized by the model's offscreen size when the render context is made.
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), MAX_WIDTH)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), MAX_HEIGHT)
        self._free_contexts()
        context = _render_context(model)
        scene = mujoco.MjvScene(model, maxgeom=_MAX_GEOM)
        # Software rendering (Mesa llvmpipe here) pays for every effect: no shadows, reflections or skybox.
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            scene.flags[flag] = False
        self._context, self._scene, self._gl = context, scene, gl

    def _ensure_sensor_context(self) -> mujoco.MjrContext:
        """The render context of :meth:`sensor_frame`: the shown arms' and hands' meshes at low detail (made on the
        first sensor frame in this GL context; the low-detail meshes are computed once per rig)."""
        if self._sensor_context is None:
            if self._low_detail is None:
                m = self.sim.model
                meshes = sorted({int(m.geom_dataid[g]) for g in self._sensor_shown()
                                 if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH})
                self._low_detail = [mesh_detail.cluster(m, mesh) for mesh in meshes]
            self._sensor_context = _render_context(mesh_detail.render_model(self.sim.model, self._low_detail))
        return self._sensor_context

    def _update(self, camera: str) -> None:
        cam_id = mujoco.mj_name2id(self.sim.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            raise InvalidArgumentError(f"unknown camera {camera!r}; cameras: {', '.join(CAMERAS)}")
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = cam_id
        mujoco.mjv_updateScene(self.sim.model, self.sim.data, self._option, self._perturb, self._camera,
                               mujoco.mjtCatBit.mjCAT_ALL, self._scene)

    def _metric_depth(self, ndc: np.ndarray) -> np.ndarray:
        """OpenGL's reversed-Z depth buffer to metres along the optical axis (as ``mujoco.Renderer`` computes it)."""
        m = self.sim.model
        zfar = np.float32(m.vis.map.zfar * m.stat.extent)
        znear = np.float32(m.vis.map.znear * m.stat.extent)
        c = np.float32(-0.5) * (-(zfar + znear) / (zfar - znear)) - np.float32(0.5)
        d = np.float32(-0.5) * (-(np.float32(2) * zfar * znear) / (zfar - znear))
        return (d / (ndc.astype(np.float64) + c)).astype(np.float32)

    def _visible(self, seg_rgb: np.ndarray) -> list[str]:
        """The objects with at least MIN_VISIBLE_PIXELS pixels in a segmented frame, most visible first."""
        scene, sim = self._scene, self.sim
        segid = (seg_rgb[..., 0].astype(np.int64) + (seg_rgb[..., 1].astype(np.int64) << 8)
                 + (seg_rgb[..., 2].astype(np.int64) << 16))            # 0: background, else segid + 1
        geom_of_seg = np.full(scene.ngeom + 1, -1, dtype=np.int64)
        for g in scene.geoms[:scene.ngeom]:
            if g.segid >= 0 and g.objtype == int(mujoco.mjtObj.mjOBJ_GEOM):
                geom_of_seg[g.segid + 1] = g.objid
        ids = geom_of_seg[np.clip(segid, 0, scene.ngeom)]
        counts = np.bincount(ids[ids >= 0], minlength=sim.model.ngeom)
        pixels = {name: int(counts[g]) for name, g in sim.object_geom.items()}
        return [name for name, c in sorted(pixels.items(), key=lambda kv: -kv[1]) if c >= MIN_VISIBLE_PIXELS]

    def _frame(self, camera: str, width: int, height: int) -> tuple[mujoco.MjrRect, np.ndarray, np.ndarray]:
        """Check the request, make sure a render context exists, and give the viewport and views of the buffers
        for a frame of ``width`` x ``height``."""
        _check_size(width, height)
        if camera not in CAMERAS:
            raise InvalidArgumentError(f"unknown camera {camera!r}; cameras: {', '.join(CAMERAS)}")
        self._ensure()
        n = width * height
        return (mujoco.MjrRect(0, 0, width, height), self._rgb[:3 * n].reshape(height, width, 3),
                self._depth[:n].reshape(height, width))

    def render(self, camera: str, width: int, height: int, segment: bool = True) -> LookResult:
        """One frame of ``width`` x ``height``: colour from a lit pass; depth and, when ``segment``, the objects in
        view from a segmented one."""
        rect, rgb_buf, depth_buf = self._frame(camera, width, height)
        sim, scene, context = self.sim, self._scene, self._context
        self._update(camera)
        mujoco.mjr_render(rect, scene, context)
        mujoco.mjr_readPixels(rgb_buf, None, rect, context)
        rgb = np.flipud(rgb_buf).copy()          # OpenGL's rows run bottom-up
        # Depth comes from a segmented pass (flat colours, no lighting or blending), as mujoco.Renderer takes it:
        # the gate's weights were trained on that depth; the same pass's colours say which geom each pixel shows.
        flags = scene.flags.copy()
        scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        try:
            mujoco.mjr_render(rect, scene, context)
            mujoco.mjr_readPixels(rgb_buf if segment else None, depth_buf, rect, context)
        finally:
            np.copyto(scene.flags, flags)
        depth = self._metric_depth(np.flipud(depth_buf))
        visible = self._visible(np.flipud(rgb_buf)) if segment else []
        return LookResult(camera, rgb, depth, visible, sim.time_s)

    def sensor_frame(self, camera: str, width: int, height: int, look_at: np.ndarray | None = None,
                     fovy_deg: float | None = None) -> LookResult:
        """What the thinking layer sees: colour and depth from one lit pass, at the network's resolution, with the
        robot's own body hidden except the arms and hands (the legs, pelvis, torso and head are out of the head
        camera's view or at its edge, and their 150k mesh vertices were most of the software rasteriser's time).
        ``look`` (:meth:`render`) shows the whole robot."""
        rect, rgb_buf, depth_buf = self._frame(camera, width, height)
        sim, scene, context = self.sim, self._scene, self._ensure_sensor_context()
        hidden = self._sensor_hidden()
        groups = sim.model.geom_group[hidden].copy()
        # The hidden geoms leave the scene through a group no option shows, for this one scene update only.
        sim.model.geom_group[hidden] = _SENSOR_HIDDEN_GROUP
        try:
            self._update(camera)
        finally:
            sim.model.geom_group[hidden] = groups
        if look_at is not None:
            _aim(scene, np.asarray(look_at, dtype=np.float64), fovy_deg)
        mujoco.mjr_render(rect, scene, context)
        mujoco.mjr_readPixels(rgb_buf, depth_buf, rect, context)
        return LookResult(camera, np.flipud(rgb_buf).copy(), self._metric_depth(np.flipud(depth_buf)), [], sim.time_s)

    def _sensor_hidden(self) -> np.ndarray:
        if self._hidden is None:
            self._hidden, self._shown = _robot_geoms_by_sensor_view(self.sim.model)
        return self._hidden

    def _sensor_shown(self) -> np.ndarray:
        self._sensor_hidden()
        return self._shown

    def _free_contexts(self) -> None:
        """Free the render contexts, if they were made in the GL context current on this thread."""
        if self._gl is getattr(_GLContext._local, "context", None):
            for context in (self._context, self._sensor_context):
                if context is not None:
                    try:
                        self._gl.make_current()
                        context.free()
                    except Exception:
                        pass
        self._context, self._sensor_context = None, None

    def close(self) -> None:
        """Free the render contexts (the shared OpenGL context stays for the next scene)."""
        self._free_contexts()
        self._scene, self._gl, self._closed = None, None, True


def _aim(scene: mujoco.MjvScene, target: np.ndarray, fovy_deg: float | None) -> None:
    """Turn the scene's (mono) camera pair toward ``target``, keeping their positions, and set their field of view."""
    for cam in scene.camera:
        pos = np.asarray(cam.pos, dtype=np.float64)
        forward = target - pos
        norm = np.linalg.norm(forward)
        if not np.isfinite(norm) or norm < 1e-6:
            return
        forward /= norm
        up = np.array([0.0, 0.0, 1.0]) - forward[2] * forward
        if np.linalg.norm(up) < 1e-6:                      # straight down or up: keep the camera's own up
            up = np.asarray(cam.up, dtype=np.float64)
        cam.forward = forward
        cam.up = up / np.linalg.norm(up)
        if fovy_deg is not None:
            half = cam.frustum_near * np.tan(np.radians(fovy_deg) / 2)
            cam.frustum_top, cam.frustum_bottom = half, -half


def _render_context(model: mujoco.MjModel) -> mujoco.MjrContext:
    try:
        context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, context)
    except Exception as exc:  # no EGL, no framebuffer: the caller reports not_available
        raise RenderError(f"offscreen rendering is not available: {exc}") from exc
    context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
    return context


def _robot_geoms_by_sensor_view(m: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """The robot's visible geoms that the sensor frame hides, and those it shows (the arms from the elbows and the
    hands)."""
    root = m.body("pelvis").rootid
    shown_bodies = ("hand", "wrist", "elbow")
    hidden, shown = [], []
    for g in range(m.ngeom):
        if m.body_rootid[m.geom_bodyid[g]] == root and m.geom_group[g] < 3:
            (shown if any(k in m.body(m.geom_bodyid[g]).name for k in shown_bodies) else hidden).append(g)
    return np.array(hidden, dtype=int), np.array(shown, dtype=int)


def look(rig: CameraRig, camera: str = "head", width: int = 320, height: int = 240) -> LookResult:
    return rig.render(camera, width, height)

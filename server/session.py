"""One server session: the robot (built on its own thread), the MCAP log, the gate and the dispatcher, opened and
closed together. The CLI opens one per process; tests open one in-process."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ctm_mcp.schemas.log import SCENE_TOPIC_MODELS, SessionMetadata
from ctm_mcp.server.dispatch import Dispatcher
from ctm_mcp.server.gate import MotionGate, NoGate
from ctm_mcp.server.mcap_log import SessionLog, open_session_log
from ctm_mcp.server.robot_thread import RobotThread

_log = logging.getLogger(__name__)


def _package_version() -> str:
    try:
        from ctm_mcp import __version__

        return str(__version__)
    except Exception:  # pragma: no cover
        return "unknown"


@dataclass
class RobotSession:
    """Everything one server process serves. Use :meth:`open`, then :meth:`close` (idempotent)."""

    thread: RobotThread
    robot: Any
    dispatcher: Dispatcher
    log: SessionLog | None

    @classmethod
    def open(cls, *, scene: str | None = None, seed: int = 0, base: str = "planar", log_dir: Path | str | None = "runs",
             gate: MotionGate | None = None, extra_metadata: dict[str, Any] | None = None,
             joint_state_hz: float = 100.0, log_options: dict[str, Any] | None = None,
             log_sinks: list[Any] | None = None) -> RobotSession:
        """Build the robot on ``base`` (``planar`` or ``floating``; raises ``SceneSpecError``, ``ModelNotFoundError``
        before anything is written), open the session log in ``log_dir`` (None: no log; ``log_options``: keyword
        arguments of ``SessionLog.open``, e.g. ``max_file_mb``, ``max_total_mb``, ``idle_hz``; the 3D scene's topics
        are registered unless ``extra_topics`` says otherwise), attach ``log_sinks`` (e.g. the live Foxglove bridge's
        ``on_message``) before anything is logged, and start the telemetry."""
        from ctm_mcp.robot import make_robot

        gate = gate or NoGate()
        thread = RobotThread()
        try:
            robot = thread.call(make_robot, scene, seed, base)
        except BaseException:
            thread.shutdown(wait=False)
            raise
        log = None
        try:
            if log_dir is not None:
                hashes = thread.call(robot.model_hashes)
                meta = SessionMetadata(seed=robot.seed, scene=robot.scene_text, base=robot.base,
                                       package_version=_package_version(),
                                       model_hashes=hashes, gate_mode=gate.mode,
                                       scene_source=getattr(robot, "scene_source", scene), **(extra_metadata or {}))
                log = open_session_log(Path(log_dir), meta.to_mcap(),
                                       **{"extra_topics": SCENE_TOPIC_MODELS, **(log_options or {})})
                for sink in log_sinks or ():
                    log.add_sink(sink)
            dispatcher = Dispatcher(robot, thread, log=log, gate=gate, scene_text=robot.scene_text, seed=robot.seed,
                                    joint_period_s=1.0 / joint_state_hz)
            dispatcher.start()
        except BaseException:
            if log is not None:
                log.close()
            thread.shutdown(wait=False)
            raise
        return cls(thread=thread, robot=robot, dispatcher=dispatcher, log=log)

    def close(self) -> None:
        """Halt any motion, stop the robot thread, finalise the log."""
        try:
            self.dispatcher.shutdown()
        finally:
            if self.log is not None:
                self.log.close()


__all__ = ["RobotSession"]

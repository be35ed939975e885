"""MuJoCo's state as a snapshot holds it, and putting it back: the integration state and the sleep state, for both
bodies' snapshots (:meth:`~.sim.Simulation.snapshot`, :meth:`~.humanoid.FloatingRobot.snapshot`)."""

from __future__ import annotations

import mujoco
import numpy as np

# MuJoCo's sleep state is not part of any mjtState: ``tree_asleep`` and the awake lists derived from it. Restored
# from the state vector alone, an object that was asleep at the snapshot stays awake (mj_forward keeps the stale
# lists and wakes it), and the same grasp from the same snapshot ended 0.07 apart in the state vector.
_SLEEP_ARRAYS = ("tree_asleep", "tree_awake", "body_awake", "body_awake_ind", "dof_awake_ind", "parent_awake_ind")
_SLEEP_COUNTS = ("ntree_awake", "nbody_awake", "nparent_awake", "nv_awake")


def sleep_state(data: mujoco.MjData) -> tuple[tuple[np.ndarray, ...], tuple[int, ...]]:
    """MuJoCo's sleep state (copies of :data:`_SLEEP_ARRAYS`, the values of :data:`_SLEEP_COUNTS`), for a snapshot."""
    return (tuple(getattr(data, a).copy() for a in _SLEEP_ARRAYS), tuple(int(getattr(data, c)) for c in _SLEEP_COUNTS))


def physics_state(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """MuJoCo's integration state (``mjSTATE_INTEGRATION``), for a snapshot that :func:`restore_physics` restores."""
    state = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_INTEGRATION))
    mujoco.mj_getState(model, data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
    return state


def restore_physics(model: mujoco.MjModel, data: mujoco.MjData, state: np.ndarray,
                    sleep: tuple[tuple[np.ndarray, ...], tuple[int, ...]]) -> None:
    """Put MuJoCo back at a snapshot: its integration state, no warnings, and the sleep state (:func:`sleep_state`)
    set after a forward pass has made the bodies' poses match the restored qpos (a sleeping body whose pose is
    stale is woken by ``mj_forward``), then a second pass."""
    mujoco.mj_setState(model, data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
    for w in range(len(data.warning)):
        data.warning[w].number = 0
    mujoco.mj_forward(model, data)
    arrays, counts = sleep
    for name, saved in zip(_SLEEP_ARRAYS, arrays, strict=True):
        getattr(data, name)[:] = saved
    for name, count in zip(_SLEEP_COUNTS, counts, strict=True):
        setattr(data, name, count)
    mujoco.mj_forward(model, data)


__all__ = ["physics_state", "restore_physics", "sleep_state"]

"""Joint states for the session log: a periodic sample copied on the robot thread (:class:`JointSample`) and
encoded on the log's writer thread straight to ``JointStateMsg`` JSON, rounded to :data:`PERIODIC_DECIMALS`
(:func:`rounded_joint_state` rounds a message model the slow way). Part of :mod:`.log_encoding`, which
re-exports these names.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import pydantic_core
from ctm_mcp.schemas import log as S

#: Periodic joint states are written rounded to this many decimals (1 µrad, 1 µrad/s, 1 µN m, 1e-6 duty): JSON
#: then carries about 8 characters a number instead of 18, a quarter of the bytes, far below what any joint
#: sensor resolves. Forced samples (the start state and the end of every job, which ``--rerun`` compares to
#: 1e-6) keep full double precision.
PERIODIC_DECIMALS = 6
_ROUNDED_ARRAYS = ("position", "velocity", "torque_command", "torque_filtered", "pwm")


class JointSample:
    """A joint state as the robot handed it over (``KitchenRobot.joint_state_sample()``: a dict of float lists, or
    of float64 arrays; or ``joint_state_rows()``, :meth:`of_rows`),
    read on the writer thread into a ``(k, n)`` float array: what :meth:`SessionLog.log_joint_state` turns a
    mapping into, so the robot thread builds no pydantic model. Encodes to the same JSON as the
    :class:`~ctm_mcp.schemas.log.JointStateMsg` it stands for (same keys in the same order; periodic samples
    rounded exactly as :func:`round` rounds to :data:`PERIODIC_DECIMALS`, NaN/inf as null).

    :meth:`of` gives None for what does not fit the fast path (a missing name list, a value that is not a number,
    ragged arrays, an unknown key): such a sample goes the general way, through ``JointStateMsg``. (A None in an
    array reads as NaN: null in the JSON either way.) :meth:`prepare`
    rounds a whole batch at once and tests its stillness.
    """

    __slots__ = ("sim_time_s", "names", "fields", "values", "base", "rounded", "still")

    def __init__(self, sim_time_s: float | None, names: list[str], fields: tuple[str, ...], values: np.ndarray,
                 base: tuple[float | None, float | None, float | None]) -> None:
        self.sim_time_s = sim_time_s
        self.names = names
        self.fields = fields  # which of _ROUNDED_ARRAYS are given, in that order (the others encode as [])
        self.values = values  # (len(fields), n) float64
        self.base = base  # base_x, base_y, base_yaw
        self.rounded: np.ndarray | None = None  # values rounded to PERIODIC_DECIMALS, once asked for
        self.still: bool | None = None  # every velocity under the log's idle velocity (set by prepare)

    @classmethod
    def of(cls, sample: Mapping[str, Any], names_cache: list | None = None) -> JointSample | None:
        """The fast form of one sample, or None where it does not fit. ``names_cache``: a one-item list holding
        the last validated name list (reused while equal). Costs one array conversion (a few µs): the robot
        thread calls it, so that the sample's float lists are freed at once, while still in its cache, and the
        writer thread reads one contiguous array instead of 230 scattered float objects."""
        if type(sample) is dict and names_cache and sample.keys() == _SAMPLE_KEYS and (
                sample["names"] is names_cache[0] or sample["names"] == names_cache[0]):
            # the robot's own sample, its names seen before: the same checks as _sample_head, inline (the robot
            # thread calls this at the joint-state rate)
            get = sample.__getitem__
            rows = [get("position"), get("velocity"), get("torque_command"), get("torque_filtered"), get("pwm")]
            t, bx, by, byaw = get("sim_time_s"), get("base_x"), get("base_y"), get("base_yaw")
            kinds = {type(r) for r in rows}
            if ((kinds == _LIST or kinds == _ARRAY) and (type(t) is float or t is None)
                    and (type(bx) is float or bx is None) and (type(by) is float or by is None)
                    and (type(byaw) is float or byaw is None)):
                try:
                    # float lists (joint_state_sample()), or float64 arrays (log_joint_rows' general way: one
                    # copy, no 215 Python floats made and read back)
                    values = np.array(rows, dtype=np.float64)
                except (TypeError, ValueError):
                    return None
                if values.ndim == 2:
                    return cls(t, names_cache[0], _ROUNDED_ARRAYS, values, (bx, by, byaw))
        head = _sample_head(sample, names_cache)
        if head is None:
            return None
        fields, t, names, base = head
        try:
            values = np.array([sample[k] for k in fields], dtype=np.float64)  # None, a string, ragged: an error
        except (TypeError, ValueError):
            return None
        if values.ndim != 2:
            if values.size or values.ndim != 1:
                return None
            values = values.reshape(len(fields), 0)
        return cls(t, names, fields, values, base)

    @classmethod
    def of_rows(cls, sim_time_s: Any, names: Any, values: Any, base: Any, names_cache: list) -> JointSample | None:
        """The fast form of ``KitchenRobot.joint_state_rows()``'s four parts, taken as they are (the array is the
        robot's fresh one: no copy, no dict), or None where they do not fit: a name list other than the one
        ``names_cache`` holds (the general way validates it first), an array that is not ``(5, len(names))``
        float64, a time or base coordinate that is not a float."""
        if (names_cache and names is names_cache[0] and type(values) is np.ndarray and values.dtype == _F64
                and values.shape == (len(_ROUNDED_ARRAYS), len(names)) and (type(sim_time_s) is float or sim_time_s is None)
                and type(base) is tuple and len(base) == 3):
            bx, by, byaw = base
            if type(bx) is float and type(by) is float and type(byaw) is float:
                return cls(sim_time_s, names, _ROUNDED_ARRAYS, values, base)
        return None

    @staticmethod
    def prepare(samples: list[JointSample], idle_velocity: float | None = None) -> None:
        """Round a batch of samples, and say whether each is still (every velocity under ``idle_velocity``), in
        one go for all those of the same shape (the writer thread does this per batch)."""
        groups: dict[tuple, list[JointSample]] = {}
        for js in samples:
            if js.rounded is None:
                groups.setdefault((js.fields, js.values.shape), []).append(js)
        for (fields, _shape), group in groups.items():
            values = np.stack([js.values for js in group]) if len(group) > 1 else group[0].values[None]
            rounded = _round_exact(values)
            still = None
            if idle_velocity is not None:
                if "velocity" in fields and values.shape[2] > 0:
                    v = values[:, fields.index("velocity"), :]
                    still = (np.abs(v) < idle_velocity).all(axis=1).tolist()  # NaN compares False: moving
                else:
                    still = [False] * len(group)
            for j, js in enumerate(group):
                js.rounded = rounded[j]
                if still is not None:
                    js.still = still[j]

    def __reduce__(self) -> tuple:
        # to the log's writer process (:mod:`~ctm_mcp.server.log_process`): the five fields, not the slots, and
        # the numbers as raw bytes (a third of the cost of pickling the array itself)
        values = self.values
        return _joint_sample, (self.sim_time_s, self.names, self.fields, values.shape, values.tobytes(), self.base)

    def row(self, field: str) -> np.ndarray | None:
        try:
            return self.values[self.fields.index(field)]
        except ValueError:
            return None

    def to_model(self) -> Any:
        """The equivalent :class:`~ctm_mcp.schemas.log.JointStateMsg` (for what wants a model)."""
        return S.JointStateMsg(sim_time_s=self.sim_time_s, names=self.names,
                               **{k: v.tolist() for k, v in zip(self.fields, self.values)},
                               base_x=self.base[0], base_y=self.base[1], base_yaw=self.base[2])

    def encode(self, now: int, rounded: bool) -> bytes:
        """The message's JSON, stamped ``now`` (ns); ``rounded``: a periodic sample (arrays and base pose to
        :data:`PERIODIC_DECIMALS`, exactly as ``round``), else full precision."""
        base = self.base
        if rounded:
            if self.rounded is None:
                self.rounded = _round_exact(self.values)
            values = self.rounded.tolist()
            base = (_round_scalar(base[0]), _round_scalar(base[1]), _round_scalar(base[2]))
        else:
            values = self.values.tolist()
        if self.fields is _ROUNDED_ARRAYS:
            p, v, tc, tf, pwm = values
        else:
            rows = dict(zip(self.fields, values))
            p, v, tc, tf, pwm = (rows.get(k, _EMPTY) for k in _ROUNDED_ARRAYS)
        return pydantic_core.to_json({
            "timestamp": {"sec": now // 1_000_000_000, "nsec": now % 1_000_000_000}, "sim_time_s": self.sim_time_s,
            "names": self.names, "position": p, "velocity": v, "torque_command": tc, "torque_filtered": tf,
            "pwm": pwm, "base_x": base[0], "base_y": base[1], "base_yaw": base[2]}, inf_nan_mode="null")


_SAMPLE_KEYS = frozenset({"sim_time_s", "names", *_ROUNDED_ARRAYS, "base_x", "base_y", "base_yaw"})
_LIST, _ARRAY = {list}, {np.ndarray}
_F64 = np.dtype(np.float64)  # a sample's five rows: all float lists, or all the robot's arrays
_EMPTY: list = []
_SCALE = 10.0 ** PERIODIC_DECIMALS


def _joint_sample(sim_time_s: Any, names: list[str], fields: tuple[str, ...], shape: tuple[int, ...], data: bytes,
                  base: tuple) -> JointSample:
    """A pickled :class:`JointSample` read back (its fields the module's own tuple again, as ``encode`` expects)."""
    values = np.frombuffer(data, dtype=np.float64).reshape(shape)
    return JointSample(sim_time_s, names, _ROUNDED_ARRAYS if fields == _ROUNDED_ARRAYS else fields, values, base)


def _sample_head(sample: Any, names_cache: list | None) -> tuple | None:
    """(fields, sim time, names, base) of a sample that fits :class:`JointSample`'s fast path, else None. The
    numbers themselves are checked by the array conversion."""
    if type(sample) is not dict:
        return None
    keys = sample.keys()
    if keys == _SAMPLE_KEYS:
        fields = _ROUNDED_ARRAYS
    elif _SAMPLE_KEYS.issuperset(keys) and "names" in keys and "sim_time_s" in keys:  # JointStateMsg's required
        fields = tuple(k for k in _ROUNDED_ARRAYS if k in keys)
    else:
        return None
    names = sample["names"]
    if type(names) is not list:
        return None
    cached = names_cache[0] if names_cache else None
    if cached is not None and (names is cached or names == cached):
        names = cached
    else:
        for n in names:
            if type(n) is not str:
                return None
        if names_cache is not None:
            names_cache[:] = [names]
    kinds = {type(sample[k]) for k in fields}
    if kinds and kinds != _LIST and kinds != _ARRAY:
        return None
    get = sample.get
    t, bx, by, byaw = get("sim_time_s"), get("base_x"), get("base_y"), get("base_yaw")
    for v in (t, bx, by, byaw):
        if v is not None and type(v) is not float:
            return None
    return fields, t, names, (bx, by, byaw)


def _round_scalar(v: Any) -> Any:
    return round(v, PERIODIC_DECIMALS) if isinstance(v, float) and math.isfinite(v) else v


def _round_exact(a: np.ndarray) -> np.ndarray:
    """``round(v, PERIODIC_DECIMALS)`` of every element, vectorised. NumPy rounds ``v * 1e6`` to an integer and
    divides back, which is Python's correctly rounded result unless ``v * 1e6`` lies within its own rounding error
    of a half, or is too large for that error to be far below 1e-6 (``|v| >= 2**31 / 1e6``): those few elements
    are rounded by Python itself. NaN and inf stay what they are (null in the JSON)."""
    with np.errstate(invalid="ignore", over="ignore"):
        y = a * _SCALE
        r = np.rint(y)
        near = np.abs(y - r) > 0.5 - 1e-6  # NaN, inf: False
        near |= np.abs(y) >= 2.0 ** 31  # inf: True (left alone below)
        r /= _SCALE
    if near.any():
        for idx in zip(*np.nonzero(near)):
            v = float(a[idx])
            if math.isfinite(v):
                r[idx] = round(v, PERIODIC_DECIMALS)
    return r


def rounded_joint_state(msg: Any) -> Any:
    def r(v: Any) -> Any:
        return round(v, PERIODIC_DECIMALS) if isinstance(v, float) and math.isfinite(v) else v

    try:
        update = {k: [r(v) for v in getattr(msg, k)] for k in _ROUNDED_ARRAYS if getattr(msg, k, None)}
        update.update({k: r(getattr(msg, k)) for k in ("base_x", "base_y", "base_yaw") if hasattr(msg, k)})
        return msg.model_copy(update=update)
    except Exception:  # a message of another shape: write it as it is
        return msg

"""The filter core: the Kalman filter that predicts and updates, apart from any sensor.

A core holds the state ``x`` (n,) and its covariance ``P`` (n, n) and does four
things: :meth:`FilterCore.predict` with a linear transition ``F`` and process
noise ``Q``, :meth:`FilterCore.innovation` of a :class:`Measurement` against
the state without changing it (so a gate can refuse the measurement), and
:meth:`FilterCore.update` to fuse it; :meth:`FilterCore.snapshot` and
:meth:`FilterCore.restore` undo. What to fuse, the gate and the health belong
to the aid source that uses the core (:class:`estimators.pose_filter.PoseFilter`).

Cores are chosen by kind through a registry (``[control.estimator] kind``)::

    core = make("ukf", P0)      # "ekf" (estimators.ekf) or "ukf" (estimators.ukf)

A new core is one file: a class decorated with ``@register("kind")``, named in
``BUILTIN``.
"""
from __future__ import annotations

import dataclasses
import importlib
from typing import Callable, Protocol

import numpy as np

#: Modules whose import registers the built-in cores.
BUILTIN = ("estimators.ekf", "estimators.ukf")

_REGISTRY: dict[str, Callable[..., "FilterCore"]] = {}


@dataclasses.dataclass(slots=True)
class Measurement:
    """One measurement to fuse: ``z = hx(x) + v``, ``v ~ N(0, R)``.

    ``hx`` maps states (..., n) to predicted measurements (..., m) (batched: a
    UKF passes all sigma points at once). ``h`` and ``H`` (m, n) are its value
    and Jacobian at the current state, which a linearising core uses (and the
    caller has mostly computed already, e.g. for R); a core that does not need
    them ignores them.
    """

    z: np.ndarray
    R: np.ndarray
    hx: Callable[[np.ndarray], np.ndarray]
    h: np.ndarray | None = None
    H: np.ndarray | None = None

    def subset(self, rows: np.ndarray) -> "Measurement":
        """The measurement of the rows ``rows`` only (e.g. one marker left out)."""
        hx = self.hx
        return Measurement(self.z[rows], self.R[np.ix_(rows, rows)], lambda x: hx(x)[..., rows],
                           None if self.h is None else self.h[rows], None if self.H is None else self.H[rows])


@dataclasses.dataclass(slots=True)
class Innovation:
    """``y = z - E[hx(x)]`` (m,) and its covariance ``S`` (m, m), with ``SI = S^-1``.

    ``work`` is the core's own by-product (e.g. the tentative posterior) that
    :meth:`FilterCore.update` may reuse for the same measurement and state.
    """

    y: np.ndarray
    S: np.ndarray
    SI: np.ndarray
    work: object = None

    @property
    def nis(self) -> float:
        """Normalised innovation squared ``y' S^-1 y``."""
        return float(self.y @ self.SI @ self.y)


class FilterCore(Protocol):
    """What :class:`~estimators.pose_filter.PoseFilter` asks of a Kalman filter."""

    kind: str

    @property
    def x(self) -> np.ndarray:
        """The state (n,) (read only: change it with :meth:`reset`)."""

    @property
    def P(self) -> np.ndarray:
        """Its covariance (n, n) (read only)."""

    def reset(self, x: np.ndarray, P: np.ndarray) -> None:
        """Set the state and covariance (copies taken)."""

    def predict(self, F: np.ndarray, Q: np.ndarray) -> None:
        """``x <- F x``, ``P <- F P F' + Q`` (the core's way of propagating it)."""

    def innovation(self, meas: Measurement) -> Innovation:
        """The innovation of ``meas`` against the current state; the state is not changed."""

    def update(self, meas: Measurement, innovation: Innovation | None = None) -> Innovation:
        """Fuse ``meas`` (``P`` kept symmetric); ``innovation``, from :meth:`innovation` of the same
        measurement at the same state, saves recomputing it. Returns the innovation fused."""

    def snapshot(self) -> object:
        """An opaque copy of the state, for :meth:`restore`."""

    def restore(self, snap: object) -> None:
        """Go back to a :meth:`snapshot`."""


class FilterpyState:
    """The state, covariance, reset and snapshot of a core that wraps a filterpy filter ``self._kf``:
    one home for what every filterpy-based core shares (:mod:`estimators.ekf`, :mod:`estimators.ukf`)."""

    _kf: object

    @property
    def x(self) -> np.ndarray:
        return self._kf.x

    @property
    def P(self) -> np.ndarray:
        return self._kf.P

    def reset(self, x: np.ndarray, P: np.ndarray) -> None:
        self._kf.x = np.array(x, dtype=float)
        self._kf.P = np.array(P, dtype=float)

    def snapshot(self) -> tuple[np.ndarray, np.ndarray]:
        return self._kf.x.copy(), self._kf.P.copy()

    def restore(self, snap: tuple[np.ndarray, np.ndarray]) -> None:
        self.reset(*snap)


def register(kind: str):
    """Class decorator: make a core class available as ``kind`` to :func:`make`."""
    def deco(cls):
        if kind in _REGISTRY and _REGISTRY[kind] is not cls:
            raise ValueError(f"filter core kind {kind!r} registered twice ({_REGISTRY[kind].__name__}, {cls.__name__})")
        cls.kind = kind
        _REGISTRY[kind] = cls
        return cls
    return deco


def kinds() -> tuple[str, ...]:
    """The registered kinds (the built-in ones imported first)."""
    for name in BUILTIN:
        importlib.import_module(name)
    return tuple(sorted(_REGISTRY))


def check_kind(kind) -> str | None:
    """None if ``kind`` names a registered core, else the problem (a config check)."""
    known = kinds()
    return None if isinstance(kind, str) and kind in known else f"is not a filter core kind (known: {', '.join(known)})"


def make(kind: str, P0: np.ndarray, x0: np.ndarray | None = None) -> FilterCore:
    """A core of ``kind`` with state ``x0`` (zeros if None) and covariance ``P0`` (n, n)."""
    problem = check_kind(kind)
    if problem:
        raise ValueError(f"filter core kind {kind!r} {problem}")
    P0 = np.asarray(P0, dtype=float)
    core = _REGISTRY[kind](P0.shape[0])
    core.reset(np.zeros(P0.shape[0]) if x0 is None else x0, P0)
    return core

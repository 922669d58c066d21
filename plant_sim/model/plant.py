"""The online suspension plant: Eq. 12 advanced one step at a time with constant memory.

``SuspensionPlant.step(u1, u2)`` advances ``t_n -> t_{n+1}`` by the sum-of-exponentials DFF scheme
(:class:`plant_sim.fde.soe.SoeStepper`) for::

    D^q1 y = z - u1,      D^q2 z = -f''(t) - A y - B y^3 - C z - D z^3 - u2

The feedback terms ``u1``, ``u2`` are written into the ``P_U1``/``P_U2`` slots of the packed parameters
and held (zero-order hold) over the step. The plant has no feedback gains of its own: it packs with
``feedback_gains=False`` (``P_K1 = P_K2 = 0``) and never reads ``params.K1``/``params.K2``, which are
the *offline* feedback gains of Eq. 12 (model inputs of ``simulate``/``analyze``, where
``u1 = K1 y``, ``u2 = K2 z`` are built in). Online, the controller closes the loop, and its config
owns the gains. Memory convention (see ``plant_sim.fde.soe``): interval ``[t_n, t_{n+1}]`` is
remembered with the force evaluated with the command held over it, at both ends; a new command takes
effect from the predictor of the step it is passed to and never rewrites the past.

Road: the paper's sine (``road=None`` or a ``SineRoad``) is evaluated analytically inside the rhs.
Any other road uses the rhs's ring table (``P_TABLE``, mode 1): the plant keeps ``2 * ROAD_BLOCK``
nodes ``f''(t_j)`` and, before the step that would need a node beyond them, overwrites the older half
with the next ``ROAD_BLOCK`` nodes (one vectorised ``road.d2f`` call per ``ROAD_BLOCK`` steps; node
times are ``j * h`` exactly as offline, so results match ``simulate`` bit for bit). The road's own cost
is then paid in that burst: negligible for a chirp or bump, ~20 us per node amortised for a
564-harmonic ISO 8608 road (its ``d2f`` sums every harmonic per node).
"""

from __future__ import annotations

import math

import numpy as np

from plant_sim.fde.errors import FdeInitializationError
from plant_sim.fde.soe import STATUS_OK, SoeStepper
from plant_sim.model.errors import ModelInitializationError, ModelOperationError
from plant_sim.model.params import SuspensionParams
from plant_sim.model.roads import Road, SineRoad
from plant_sim.model.suspension import P_TABLE, P_U1, P_U2, pack_params, suspension_rhs

#: Road-table nodes computed per refill (non-sine roads); the ring holds twice as many.
ROAD_BLOCK = 64


class SuspensionPlant:
    """Eq. 12 stepped online with feedback terms supplied per step (see the module docstring).

    Args:
        params: the suspension (orders ``q1``, ``q2`` included). Its offline feedback gains ``K1``/``K2``
            are not read: the plant's feedback is ``u1``/``u2`` per step.
        road: ``None`` (the paper's sine from ``params.A0``, ``params.omega``) or any ``Road``.
        h: step [s] (> 0).
        y0: initial relative displacement [m]; z0: initial velocity state [m/s].
        tol: relative tolerance of the memory's sum of exponentials (``SoeStepper``).

    Attributes:
        t: current time [s]; n: steps taken; y, z: current state; x: body displacement ``y + f(t)`` [m];
        road_m: road displacement ``f(t)`` [m]; params; road; h.

    Raises:
        ModelInitializationError: invalid ``h``, ``y0``, ``z0`` or ``tol`` (named).
    """

    def __init__(self, params: SuspensionParams, road: Road | None = None, h: float = 0.001,
                 y0: float = 0.0, z0: float = 0.0, tol: float = 1e-10) -> None:
        for name, value in (("h", h), ("y0", y0), ("z0", z0), ("tol", tol)):
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ModelInitializationError(f"{name}={value!r} must be a finite number")
        if not h > 0.0:
            raise ModelInitializationError(f"h={h!r} must be > 0 (s)")
        self.params = params
        self.road: Road = SineRoad(params.A0, params.omega) if road is None else road
        self.h = float(h)
        self._sine = isinstance(self.road, SineRoad)
        ring = 1 if self._sine else 2 * ROAD_BLOCK
        packed = pack_params(params, self.road, self.h, ring - 1, table_len=None if self._sine else ring,
                             feedback_gains=False)
        self._table_end = ring  # nodes [table_end - ring, table_end) are in the ring
        try:
            self._stepper = SoeStepper(suspension_rhs, np.array([params.q1, params.q2]), [y0, z0], self.h,
                                       packed, tol)
        except FdeInitializationError as err:
            raise ModelInitializationError(str(err)) from err
        self.packed = self._stepper.params
        self._state = self._stepper.state  # read-only view of the stepper's (y, z)
        self._kernel, self._kernel_args = self._stepper.prepare_step()  # JIT now, not in the first step
        self._n = 0

    # -- state ---------------------------------------------------------------------------------------
    @property
    def n(self) -> int:
        """Steps taken."""
        return self._n

    @property
    def t(self) -> float:
        """Current time ``n h`` [s]."""
        return self._n * self.h

    @property
    def y(self) -> float:
        """Relative displacement ``x - f`` [m]."""
        return float(self._state[0])

    @property
    def z(self) -> float:
        """Velocity state [m/s]."""
        return float(self._state[1])

    @property
    def road_m(self) -> float:
        """Road displacement ``f(t)`` [m] at the current time."""
        return float(np.asarray(self.road.f(self.t)))

    @property
    def x(self) -> float:
        """Body displacement ``y + f(t)`` [m]."""
        return float(self._state[0]) + self.road_m

    # -- stepping ------------------------------------------------------------------------------------
    def step(self, u1: float, u2: float) -> tuple[float, float]:
        """Advance one step with ``u1`` (y equation) and ``u2`` (z equation) held over it; return (y, z).

        Raises:
            ModelInitializationError: ``u1`` or ``u2`` not finite (the state is unchanged).
            ModelOperationError: the state diverged (not finite or beyond 1e8); it stays at step ``n``.
        """
        if not (math.isfinite(u1) and math.isfinite(u2)):
            raise ModelInitializationError(f"commands u1={u1!r}, u2={u2!r} must be finite")
        packed = self.packed
        packed[P_U1] = u1
        packed[P_U2] = u2
        if not self._sine and self._n + 1 >= self._table_end:
            self._refill()
        if self._kernel(*self._kernel_args) != STATUS_OK:
            raise ModelOperationError(
                f"plant state diverged at t={(self._n + 1) * self.h:.6g} s (step {self._n + 1}) "
                f"from y={self._state[0]:.6g} m, z={self._state[1]:.6g} m/s")
        self._n += 1
        s = self._state
        return float(s[0]), float(s[1])

    def _refill(self) -> None:
        """Overwrite the older half of the road ring with the next ``ROAD_BLOCK`` nodes."""
        first = self._table_end
        ring = 2 * ROAD_BLOCK
        accel = np.asarray(self.road.d2f(self.h * np.arange(first, first + ROAD_BLOCK, dtype=np.float64)),
                           dtype=np.float64)
        if not np.all(np.isfinite(accel)):
            bad = int(np.flatnonzero(~np.isfinite(accel))[0])
            raise ModelOperationError(f"road {self.road.describe()} gives a non-finite acceleration "
                                      f"at t={(first + bad) * self.h:.6g} s")
        slot = P_TABLE + first % ring
        self.packed[slot : slot + ROAD_BLOCK] = accel
        self._table_end = first + ROAD_BLOCK


"""Offline simulation of the suspension (Eq. 12) and its result object with ``.npz``/``.csv`` I/O."""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bridge.files import publish_mode
from plant_sim.model.errors import ModelInitializationError, ResultIOError
from plant_sim.model.params import SuspensionParams
from plant_sim.model.roads import Road, SineRoad

_CSV_MAGIC = "# mrhil-simulation "
_COLUMNS = ("t", "y", "z", "x", "f")


@dataclass(frozen=True)
class SimulationResult:
    """A suspension trajectory on the grid ``t_n = t0 + n h``.

    Attributes:
        t: (n+1,) time [s]; y: relative displacement x - f [m]; z: velocity state [m/s];
        x: body displacement y + f [m]; f: road displacement [m] (all (n+1,)).
        params: the SuspensionParams used; road: description of the road excitation.
        method: solver (``direct``/``fft``/``soe``); tol: soe tolerance (None for exact-sum methods).
        h: step [s]; wall_time_s: solver wall time; status: ``ok``/``diverged``; message: outcome.
        n_requested: steps requested (``len(t) - 1`` is the number done).
    """

    t: np.ndarray
    y: np.ndarray
    z: np.ndarray
    x: np.ndarray
    f: np.ndarray
    params: SuspensionParams
    road: str
    method: str
    tol: float | None
    h: float
    wall_time_s: float
    status: str
    message: str
    n_requested: int

    @property
    def n_done(self) -> int:
        """Steps completed."""
        return int(self.t.size - 1)

    def metadata(self) -> dict[str, Any]:
        """Everything except the arrays, JSON-serialisable."""
        return {
            "params": self.params.as_dict(),
            "road": self.road,
            "method": self.method,
            "tol": self.tol,
            "h": self.h,
            "wall_time_s": self.wall_time_s,
            "status": self.status,
            "message": self.message,
            "n_requested": self.n_requested,
        }

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write to ``path`` (``.npz`` or ``.csv``) atomically: a temp file in the same folder, then rename.

        Raises:
            ResultIOError: an unsupported extension or a write failure (no partial file is left).
        """
        out = Path(path)
        suffix = out.suffix.lower()
        if suffix not in (".npz", ".csv"):
            raise ResultIOError(f"output {str(out)!r} must end in .npz or .csv")
        directory = out.parent if str(out.parent) else Path(".")
        try:
            fd, tmp_name = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=directory)
        except OSError as err:
            raise ResultIOError(f"cannot create a file in {str(directory)!r}: {err}") from err
        tmp = Path(tmp_name)
        try:
            with os.fdopen(fd, "wb") as fh:
                if suffix == ".npz":
                    np.savez(fh, t=self.t, y=self.y, z=self.z, x=self.x, f=self.f,
                             metadata=np.array(json.dumps(self.metadata())))  # fmt: skip
                else:
                    fh.write((_CSV_MAGIC + json.dumps(self.metadata()) + "\n").encode())
                    fh.write((",".join(_COLUMNS) + "\n").encode())
                    data = np.column_stack([self.t, self.y, self.z, self.x, self.f])
                    np.savetxt(fh, data, delimiter=",", fmt="%.17g")
                fh.flush()
                os.fsync(fh.fileno())
            publish_mode(tmp)  # mkstemp made it 0600: the saved file gets the mode the umask allows
            os.replace(tmp, out)
        except OSError as err:
            tmp.unlink(missing_ok=True)
            raise ResultIOError(f"cannot write {str(out)!r}: {err}") from err
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return out

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> SimulationResult:
        """Read a result written by :meth:`save`.

        Raises:
            ResultIOError: missing file, unsupported extension or malformed content.
        """
        src = Path(path)
        suffix = src.suffix.lower()
        try:
            if suffix == ".npz":
                with np.load(src, allow_pickle=False) as z:
                    meta = json.loads(str(z["metadata"]))
                    arrays = {k: np.asarray(z[k], dtype=np.float64) for k in _COLUMNS}
            elif suffix == ".csv":
                with src.open() as fh:
                    first = fh.readline()
                    if not first.startswith(_CSV_MAGIC):
                        raise ResultIOError(f"{str(src)!r} is not an mrhil simulation CSV (no metadata line)")
                    meta = json.loads(first[len(_CSV_MAGIC) :])
                    header = fh.readline().strip().split(",")
                    if tuple(header) != _COLUMNS:
                        raise ResultIOError(f"{str(src)!r}: columns {header} must be {list(_COLUMNS)}")
                    data = np.loadtxt(fh, delimiter=",", ndmin=2)
                arrays = {k: data[:, i].copy() for i, k in enumerate(_COLUMNS)}
            else:
                raise ResultIOError(f"input {str(src)!r} must end in .npz or .csv")
            return cls(params=SuspensionParams(**meta["params"]), road=meta["road"], method=meta["method"],
                       tol=meta["tol"], h=float(meta["h"]), wall_time_s=float(meta["wall_time_s"]),
                       status=meta["status"], message=meta["message"], n_requested=int(meta["n_requested"]),
                       **arrays)  # fmt: skip
        except ResultIOError:
            raise
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise ResultIOError(f"cannot read simulation result {str(src)!r}: {err}") from err


def simulate(
    params: SuspensionParams | None = None,
    road: Road | None = None,
    y0: float = 0.0,
    z0: float = 0.0,
    h: float = 0.01,
    t_end: float = 600.0,
    method: str = "fft",
    *,
    corrector_iterations: int = 1,
    soe_tol: float = 1e-10,
    t0: float = 0.0,
    divergence_bound: float = 1e8,
    progress: Callable[[int, int], None] | None = None,
) -> SimulationResult:
    """Integrate Eq. 12 from ``(y0, z0)`` at ``t0`` to ``t_end`` with step ``h`` by ``method``.

    The number of steps is ``round((t_end - t0) / h)``. ``road=None`` is the paper's sine from
    ``params.A0`` and ``params.omega``. Divergence (non-finite state or ``|y|``, ``|z|`` above
    ``divergence_bound``) ends the run early with ``status == "diverged"``; the partial trajectory
    is returned.

    Raises:
        ModelInitializationError: invalid ``h``, ``t_end``, ``y0``/``z0`` (named).
        plant_sim.fde.FdeInitializationError: a solver input the solver rejects (an unknown method).
        plant_sim.fde.FdeOperationError: the method's backend is unavailable.

    ``params.K1``/``params.K2`` are Eq. 12's offline feedback gains, model inputs of this run.
    """
    from plant_sim.fde import solve
    from plant_sim.model.suspension import pack_params, suspension_rhs

    p = SuspensionParams() if params is None else params
    for name, value in (("h", h), ("t_end", t_end), ("t0", t0), ("y0", y0), ("z0", z0)):
        if not math.isfinite(float(value)):
            raise ModelInitializationError(f"{name}={value!r} must be finite")
    if not h > 0.0:
        raise ModelInitializationError(f"h={h!r} must be > 0")
    n_steps = round((t_end - t0) / h)
    if n_steps < 1:
        raise ModelInitializationError(f"t_end={t_end!r} must exceed t0={t0!r} by at least one step h={h!r}")
    the_road: Road = SineRoad(p.A0, p.omega) if road is None else road
    packed = pack_params(p, the_road, h, n_steps, t0=t0)
    sol = solve(suspension_rhs, np.array([p.q1, p.q2]), np.array([y0, z0], dtype=np.float64), h, n_steps,
                packed, method=method, corrector_iterations=corrector_iterations, soe_tol=soe_tol, t0=t0,
                divergence_bound=divergence_bound, progress=progress)  # fmt: skip
    t = np.asarray(sol.t, dtype=np.float64)
    y = np.ascontiguousarray(sol.u[:, 0])
    z = np.ascontiguousarray(sol.u[:, 1])
    f = np.asarray(the_road.f(t), dtype=np.float64)
    return SimulationResult(t=t, y=y, z=z, x=y + f, f=f, params=p, road=the_road.describe(),
                            method=sol.method, tol=sol.tol, h=float(h), wall_time_s=sol.wall_time_s,
                            status=sol.status, message=sol.message, n_requested=n_steps)  # fmt: skip

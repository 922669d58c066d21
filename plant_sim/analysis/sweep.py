"""Parameter sweeps: one classification per parameter point, in parallel, resumable.

A sweep is a list of *tasks* (plain JSON-able dicts: the base parameters, the overrides of this point,
the run settings). :func:`run_point` turns one task into one result dict, deterministically: the same
task gives bit-identical numbers wherever it runs, so a sweep on a local process pool (the default),
serially (``workers=1``), or on a Dask distributed cluster (``scheduler="tcp://HOST:PORT"``) gives
identical results (timings aside, which are kept under ``"timing"``).

Resume: with a ``checkpoint`` path, every finished point is appended as one JSON line (flushed and
fsynced) keyed by a hash of its task; a rerun skips the keys already there. Changing any setting
changes the keys, so stale points are never reused.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from plant_sim.analysis.classify import ClassifyConfig
from plant_sim.errors import PlantSimInitializationError, PlantSimOperationError

PARAM_NAMES = ("q", "q1", "q2", "omega", "k1", "k2", "c1", "c2", "K1", "K2", "A0", "m")
"""Sweepable parameters (SuspensionParams fields; ``q`` sets q1 = q2)."""


class SweepError(PlantSimInitializationError):
    """A bad sweep setting (unknown parameter, empty grid, bad scheduler address); names the value.

    A ``ValueError``."""


class SchedulerError(PlantSimOperationError):
    """The Dask scheduler could not be reached (names the address); a ``RuntimeError``."""


@dataclass(frozen=True)
class SweepSettings:
    """Run settings of every point: initial condition, step h (s), run length and transient (s)."""

    y0: float = 0.0
    z0: float = 0.0
    h: float = 0.01
    t_end: float = 600.0
    transient_s: float = 200.0
    method: str = "fft"
    lyapunov: bool = False
    separation: bool = False
    n_keep: int = 100  # section points kept per parameter value (the last ones)
    config: ClassifyConfig = field(default_factory=ClassifyConfig)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def params_to_dict(params: Any) -> dict[str, float]:
    """The SuspensionParams fields as floats."""
    names = ("m", "k1", "k2", "c1", "c2", "A0", "omega", "K1", "K2", "q1", "q2")
    return {n: float(getattr(params, n)) for n in names}


def check_param(name: str) -> str:
    if name not in PARAM_NAMES:
        raise SweepError(f"unknown parameter {name!r}; choose one of {', '.join(PARAM_NAMES)}")
    return name


def make_tasks(base: Any, grid: Sequence[dict[str, float]], settings: SweepSettings) -> list[dict[str, Any]]:
    """One task per point of ``grid`` (each a dict of parameter overrides). Raises SweepError."""
    if not grid:
        raise SweepError("the parameter grid is empty")
    base_d = params_to_dict(base) if not isinstance(base, dict) else dict(base)
    s = settings.to_dict()
    tasks = []
    for i, over in enumerate(grid):
        for k in over:
            check_param(k)
        tasks.append({"index": i, "base": base_d, "over": {k: float(v) for k, v in over.items()},
                      "settings": s})
    return tasks


def task_key(task: dict[str, Any]) -> str:
    blob = json.dumps({k: task[k] for k in ("base", "over", "settings")}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


def build_params(base: dict[str, float], over: dict[str, float]) -> Any:
    """SuspensionParams from the base dict with ``over`` applied (``q`` sets both orders)."""
    from plant_sim.model import SuspensionParams

    changes = dict(base)
    for k, v in over.items():
        if k == "q":
            changes["q1"] = v
            changes["q2"] = v
        else:
            changes[k] = v
    return SuspensionParams(**changes)


def _finite(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def run_point(task: dict[str, Any]) -> dict[str, Any]:
    """Classify one point; a pure function of the task (see module docstring)."""
    from plant_sim.analysis.classify import classify

    start = time.perf_counter()
    s = dict(task["settings"])
    cfg = ClassifyConfig(**s.pop("config"))
    params = build_params(task["base"], task["over"])
    r = classify(
        params, None, s["y0"], s["z0"], s["h"], s["t_end"], s["transient_s"], s["method"],
        lyapunov=s["lyapunov"], separation=s["separation"], config=cfg,
    )
    n_keep = int(s["n_keep"])
    sec = r.section
    xs = [] if sec is None else [float(v) for v in sec.x[-n_keep:]]
    zs = [] if sec is None else [float(v) for v in sec.z[-n_keep:]]
    sep = r.separation or {}
    return {
        "index": task["index"],
        "key": task_key(task),
        "over": task["over"],
        "class": r.cls,
        "period": r.period,
        "lyapunov": _finite(r.lyapunov),
        "zero_one_K": _finite(r.zero_one_K),
        "separation_growth_per_s": _finite(sep.get("growth_rate_per_s")),
        "section_points": r.section_points,
        "n_section": r.n_section,
        "amplitude_m": _finite(r.amplitude_m),
        "broadband_fraction": None if r.spectrum is None else _finite(r.spectrum["broadband_fraction"]),
        "notes": r.notes,
        "section_x": xs,
        "section_z": zs,
        "timing": {"wall_s": time.perf_counter() - start, "pid": os.getpid()},
    }


def read_checkpoint(path: Path) -> dict[str, dict[str, Any]]:
    """Finished points by key; a torn last line (interrupted write) is ignored."""
    done: dict[str, dict[str, Any]] = {}
    if not path.exists():
        return done
    with path.open() as fh:
        for line in fh:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            done[rec["key"]] = rec
    return done


def _executor_map(
    tasks: list[dict[str, Any]], workers: int | None, scheduler: str | None
) -> Iterable[dict[str, Any]]:
    """Yield results as they finish: serial, local process pool, or Dask distributed."""
    if scheduler:
        if "://" not in scheduler:
            raise SweepError(f"scheduler {scheduler!r} must look like tcp://HOST:PORT")
        from distributed import Client, as_completed

        try:
            client = Client(scheduler, timeout=30)
        except (OSError, TimeoutError) as err:
            raise SchedulerError(f"cannot reach the Dask scheduler {scheduler!r}: {err}") from err
        with client:
            futures = client.map(run_point, tasks, pure=False)
            for fut in as_completed(futures):
                yield fut.result()
        return
    n = workers if workers is not None else (os.cpu_count() or 1)
    if n <= 1 or len(tasks) == 1:
        for t in tasks:
            yield run_point(t)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures import as_completed as cf_completed

    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
    pool = ProcessPoolExecutor(max_workers=min(n, len(tasks)), mp_context=ctx)
    try:
        futs = [pool.submit(run_point, t) for t in tasks]
        for f in cf_completed(futs):
            yield f.result()
    except BaseException:
        # an interrupt (or a failed point): drop the queued points at once; finished ones are already
        # in the checkpoint, so a rerun resumes from there
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def run_sweep(
    tasks: list[dict[str, Any]],
    checkpoint: Path | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    desc: str = "sweep",
    on_result: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run all tasks (skipping those in ``checkpoint``); returns results sorted by task index.

    ``workers``: local processes (default: all CPUs; 1 = serial, in this process). ``scheduler``:
    a Dask distributed scheduler address instead. Raises SweepError for a malformed scheduler address,
    SchedulerError if it cannot be reached, and re-raises a worker's exception.
    """
    done = read_checkpoint(checkpoint) if checkpoint else {}
    by_key = {task_key(t): t for t in tasks}
    results = {by_key[k]["index"]: {**v, "index": by_key[k]["index"]} for k, v in done.items() if k in by_key}
    todo = [t for k, t in by_key.items() if k not in done]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), initial=len(tasks) - len(todo), desc=desc, unit="pt", leave=False)
    fh = None
    if checkpoint is not None:
        checkpoint.parent.mkdir(parents=True, exist_ok=True)
        fh = checkpoint.open("a")
    try:
        for res in _executor_map(todo, workers, scheduler) if todo else ():
            results[res["index"]] = res
            if fh is not None:
                fh.write(json.dumps(res) + "\n")
                fh.flush()
                os.fsync(fh.fileno())
            if on_result is not None:
                on_result(res)
            if bar is not None:
                bar.update(1)
    finally:
        if fh is not None:
            fh.close()
        if bar is not None:
            bar.close()
    return [results[i] for i in sorted(results)]


def comparable(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Results without their timing (for identity checks between executors)."""
    return [{k: v for k, v in r.items() if k != "timing"} for r in results]

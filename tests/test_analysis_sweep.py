"""Sweeps: local pool vs serial vs Dask LocalCluster give identical results; resume after an interrupt."""

from __future__ import annotations

import json

import pytest
from conftest import REQUIRE_ANALYSIS_ENV, import_or_require

from plant_sim.analysis.bifurcation import bifurcation, linspace_values
from plant_sim.analysis.gains import suggest
from plant_sim.analysis.ranges import class_intervals, transitions
from plant_sim.analysis.sweep import SweepError, SweepSettings, comparable, make_tasks, run_sweep
from plant_sim.model import SuspensionParams

SHORT = SweepSettings(t_end=40.0, transient_s=20.0, h=0.01, n_keep=10)
BASE = SuspensionParams(q1=0.98, q2=0.98, omega=7.78)
VALUES = [0.9, 0.95, 0.98, 1.0]


def _tasks():
    return make_tasks(BASE, [{"q": v} for v in VALUES], SHORT)


def test_local_pool_equals_serial():
    serial = run_sweep(_tasks(), workers=1, progress=False)
    pool = run_sweep(_tasks(), workers=2, progress=False)
    assert comparable(serial) == comparable(pool)
    assert [r["over"]["q"] for r in pool] == VALUES
    assert all(len(r["section_x"]) == 10 for r in pool if r["class"] != "escape")
    assert any(r["class"] != "escape" for r in pool)


def test_dask_local_cluster_equals_local_pool():
    distributed = import_or_require("distributed", REQUIRE_ANALYSIS_ENV, "the `analysis` extra")
    local = run_sweep(_tasks(), workers=2, progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0", host="127.0.0.1") as cluster:
        remote = run_sweep(_tasks(), scheduler=cluster.scheduler_address, progress=False)
    assert comparable(remote) == comparable(local)


def test_bifurcation_resumes_from_checkpoint(tmp_path):
    values = linspace_values(0.9, 1.0, 3)
    full = bifurcation("q", values, BASE, SHORT, tmp_path / "a", workers=1, progress=False)
    # simulate an interrupt: keep only the first finished point, plus a torn line
    ckpt = tmp_path / "b" / "checkpoint.jsonl"
    ckpt.parent.mkdir()
    lines = (tmp_path / "a" / "checkpoint.jsonl").read_text().splitlines()
    ckpt.write_text(lines[0] + "\n" + lines[1][:40])
    first = json.loads(lines[0])
    resumed = bifurcation("q", values, BASE, SHORT, tmp_path / "b", workers=1, progress=False)
    assert comparable(resumed.results) == comparable(full.results)
    kept = next(r for r in resumed.results if r["key"] == first["key"])
    assert kept["timing"] == first["timing"]  # reused, not recomputed
    for name in ("classes.csv", "points.csv", "bifurcation.json", "bifurcation.png"):
        assert (tmp_path / "b" / name).stat().st_size > 0
    header = (tmp_path / "b" / "classes.csv").read_text().splitlines()[0]
    assert header.startswith("q,class,period,lyapunov,zero_one_K")


def test_changed_settings_do_not_reuse_checkpoint(tmp_path):
    values = [0.95]
    a = bifurcation("q", values, BASE, SHORT, tmp_path, workers=1, progress=False, figure=False)
    other = SweepSettings(t_end=41.0, transient_s=20.0, h=0.01, n_keep=10)
    b = bifurcation("q", values, BASE, other, tmp_path, workers=1, progress=False, figure=False)
    assert a.results[0]["key"] != b.results[0]["key"]


def test_unknown_parameter_is_named():
    with pytest.raises(SweepError, match="'zeta'"):
        make_tasks(BASE, [{"zeta": 1.0}], SHORT)
    with pytest.raises(SweepError, match="tcp://"):
        run_sweep(_tasks()[:1], scheduler="localhost", progress=False)


def test_class_intervals_and_transitions():
    vals = [1.0, 2.0, 3.0, 4.0, 5.0]
    iv = class_intervals(vals, ["period-1", "period-2", "chaotic", "chaotic", "period-1"], group=True)
    assert [(i.cls, i.lo, i.hi, i.n) for i in iv] == [("periodic", 1.0, 2.0, 2), ("chaotic", 3.0, 4.0, 2),
                                                       ("periodic", 5.0, 5.0, 1)]
    tr = transitions(iv)
    assert tr[0]["between"] == [2.0, 3.0] and tr[1]["to"] == "periodic"


def test_gain_suggestion_needs_a_margin():
    k1 = [0.0, 1.0, 2.0, 3.0]
    k2 = [0.0, 1.0, 2.0]
    p1 = "period-1"
    classes = [["chaotic", p1, p1, p1], ["chaotic", p1, p1, p1], ["chaotic", "chaotic", p1, p1]]
    amp = [[0.1] * 4 for _ in k2]
    s0 = suggest(k1, k2, classes, amp, margin=0)
    assert (s0["K1"], s0["K2"]) == (1.0, 0.0)
    s1 = suggest(k1, k2, classes, amp, margin=1)
    assert (s1["K1"], s1["K2"]) == (2.0, 0.0)  # (1, 0) borders chaos
    assert suggest(k1, k2, [["chaotic"] * 4] * 3, amp, margin=0) is None


def test_interrupted_pool_sweep_keeps_finished_points_and_resumes(tmp_path):
    ckpt = tmp_path / "checkpoint.jsonl"
    tasks = make_tasks(BASE, [{"q": v} for v in (0.80, 0.82, 0.84, 0.86, 0.88, 0.90)], SHORT)

    def interrupt(_res):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(tasks, ckpt, workers=2, progress=False, on_result=interrupt)
    kept = ckpt.read_text().splitlines()
    assert 1 <= len(kept) < len(tasks)
    done = run_sweep(tasks, ckpt, workers=2, progress=False)
    assert [r["over"]["q"] for r in done] == [0.80, 0.82, 0.84, 0.86, 0.88, 0.90]
    assert len(ckpt.read_text().splitlines()) == len(tasks)
    assert comparable(done) == comparable(run_sweep(tasks, workers=1, progress=False))

"""The claim-by-claim analyses of the paper report (called by :func:`report.generate_report`).

Each ``..._claim(s)`` function runs its sweeps/cases through the report's
:class:`~plant_sim.analysis.report_runner.ReportRunner`, draws its figures and appends one
:class:`~plant_sim.analysis.report_runner.Row` per claim (paper says / we computed / verdict, with details).
"""

from __future__ import annotations

import time
from typing import Any

from plant_sim.analysis import report_claims as rc
from plant_sim.analysis.bifurcation import BifurcationResult, linspace_values, plot_bifurcation
from plant_sim.analysis.classify import ClassifyResult
from plant_sim.analysis.report_figs import plot_case, plot_cases, plot_threshold_sensitivity
from plant_sim.analysis.report_runner import (
    ReportRunner,
    Row,
    checkpoint_lines,
    describe,
    format_range_classes,
    separation_rate,
)
from plant_sim.analysis.sweep import SweepSettings
from plant_sim.model.params import SuspensionParams


def claim_integer(run: ReportRunner, rows: list[Row]) -> None:
    c = run.cfg
    p = SuspensionParams(q1=1.0, q2=1.0, omega=8.0)
    r, case = run.case(p, "q = 1, ω = 8", h=c.h_integer)
    plot_case(case, run.fig_dir / "fig02_integer_order.png", "Integer order, ω = 8 (cf. Fig. 2)")
    det = [
        f"- y0 = {c.y0}, z0 = {c.z0}, h = {c.h_integer}, t_end = {c.t_end:g} s, transient "
        f"{c.transient_s:g} s: "
        f"{describe(r)}; separation growth {separation_rate(r)}; broadband power "
        f"{(r.spectrum or {}).get('broadband_fraction', float('nan')):.3f}"
    ]
    classes = [r.cls]
    for h, t_end, label in ((c.h_integer / 2, None, "h/2"), (None, 2 * c.t_end, "2·t_end")):
        rr, _ = run.case(p, label, h=h or c.h_integer, t_end=t_end, separation=False)
        det.append(f"- {label}: {describe(rr)}")
        classes.append(rr.cls)
    for ic in c.ics[1:]:
        rr, _ = run.case(p, f"ic {ic}", h=c.h_integer, ic=ic, separation=False)
        det.append(f"- initial condition (y0, z0) = {ic}: {describe(rr)}")
        classes.append(rr.cls)
    n_chaos = sum(x == "chaotic" for x in classes)
    verdict = (
        rc.REPRODUCES
        if r.cls == "chaotic" and n_chaos == len(classes)
        else (rc.PARTLY if n_chaos else rc.DOES_NOT)
    )
    rows.append(
        Row(
            "Integer order (q = 1) at ω = 8 is chaotic (Fig. 2)",
            "chaotic: irregular response, Poincaré points fill an area, largest Lyapunov exponent > 0",
            f"{describe(r)}; {n_chaos}/{len(classes)} runs (h, length, ICs) chaotic",
            verdict,
            det,
        )
    )


def q_claims(run: ReportRunner, rows: list[Row]) -> None:
    c = run.cfg
    base = SuspensionParams(omega=8.0)
    coarse = run.sweep(
        "q", "q", c.q_sweep, base, fig="fig03a_x_q.png", title="x–q bifurcation, ω = 8 (cf. Fig. 3a)"
    )
    plot_bifurcation(
        "q",
        coarse.values,
        coarse.results,
        run.fig_dir / "fig03b_z_q.png",
        "z–q bifurcation, ω = 8 (cf. Fig. 3b, D^q x)",
        coord="z",
    )
    fine = run.sweep("q_fine", "q", c.q_fine, base)
    variants = [(f"h={c.h}, t_end={c.t_end:g}", fine)]
    lo, hi, _ = c.q_fine
    for label, st in _variant_settings(run):
        variants.append((label, run.sweep(f"q_fine_{_slug(label)}", "q", (lo, hi, c.sens_num), base, st)))
    plot_threshold_sensitivity(
        [(lab, v.values, v.classes()) for lab, v in variants],
        "q",
        run.fig_dir / "sens_q.png",
        "q threshold sensitivity (ω = 8)",
    )
    agree = rc.agreement(rc.Q_CLAIM, coarse.values, coarse.classes())
    th = [
        (
            lab,
            rc.upper_threshold(v.values, v.classes(), False),
            rc.upper_threshold(v.values, v.classes(), True),
        )
        for lab, v in variants
    ]
    base_np, base_ch = th[0][1], th[0][2]
    det = [
        f"- coarse sweep {c.q_sweep[0]:g}–{c.q_sweep[1]:g}, {c.q_sweep[2]} values (step "
        f"{(c.q_sweep[1] - c.q_sweep[0]) / max(1, c.q_sweep[2] - 1):.4g}): "
        f"{format_range_classes(coarse.values, coarse.classes())}",
        f"- agreement with the paper over the coarse sweep: strict {_pct(agree['strict'])}, "
        f"criterion {_pct(agree['criterion'])}, escapes {agree['escapes']} ({_parts(agree)})",
        "- threshold = smallest swept q above which every swept q is non-periodic (criterion) / "
        "chaotic (strict):",
    ]
    for lab, np_th, ch_th in th:
        det.append(f"  - {lab}: non-periodic from q = {_num(np_th)}; chaotic from q = {_num(ch_th)}")
    step = (hi - lo) / max(1, c.q_fine[2] - 1)
    verdict = rc.verdict_from(agree["strict"], agree["criterion"])
    top = [cl for v, cl in zip(coarse.values, coarse.classes(), strict=True) if v >= 0.976]
    rows.append(
        Row(
            "q threshold: periodic for q ≤ 0.974, chaotic for q ≥ 0.976 (Fig. 3, ω = 8)",
            rc.Q_CLAIM.text,
            f"non-periodic from q = {_num(base_np)} (fine step {step:.3g}), chaotic from q = "
            f"{_num(base_ch)}; classes in [0.976, 1]: {rc.count_classes(top)}",
            verdict,
            det,
        )
    )

    cases = []
    det4 = []
    n_ok = 0
    for q in c.fig4_q:
        r, case = run.case(base.replace(q1=q, q2=q), f"q = {q:g}")
        cases.append(case)
        paper = rc.PAPER_FIG4.get(q, "?")
        ok = (paper == "periodic" and rc.is_periodic(r.cls)) or (paper == "chaotic" and r.cls == "chaotic")
        n_ok += ok
        det4.append(f"- q = {q:g}: paper {paper}; we {describe(r)}, separation growth {separation_rate(r)}")
    plot_cases(
        cases, run.fig_dir / "fig04_q_cases.png", "Phase trajectory, time response, section (cf. Fig. 4)"
    )
    rows.append(
        Row(
            "Fig. 4 representative orders (ω = 8)",
            "0.6, 0.974 periodic; 0.976, 0.99, 0.997, 1.0 chaotic",
            f"{n_ok}/{len(c.fig4_q)} match",
            rc.verdict_from(n_ok / len(c.fig4_q), None),
            det4,
        )
    )


def _variant_settings(run: ReportRunner) -> list[tuple[str, SweepSettings]]:
    c = run.cfg
    return [
        (f"h={c.h / 2:g}", run.settings(h=c.h / 2)),
        (f"t_end={2 * c.t_end:g}", run.settings(t_end=2 * c.t_end)),
        (f"ic={c.alt_ic}", run.settings(ic=c.alt_ic)),
    ]


def _slug(label: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in label).strip("_")


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.0f} %"


def _num(v: float | None, none: str = "none (the top of the range is not)") -> str:
    return none if v is None else f"{v:.6g}"


def _parts(ag: dict[str, Any]) -> str:
    out = []
    for key, name in (("chaotic_part", "paper-chaotic part"), ("periodic_part", "paper-periodic part")):
        f = ag.get(key)
        if f is not None:
            out.append(f"{name}: strict {_pct(f[0])}, criterion {_pct(f[1])}")
    return "; ".join(out)


def _onset(v: float | None) -> str:
    return _num(v, "none in the sweep")


def _section5_base() -> SuspensionParams:
    return SuspensionParams()


def omega_claim(run: ReportRunner, rows: list[Row]) -> None:
    c = run.cfg
    base = _section5_base().replace(q1=c.section5_q, q2=c.section5_q)
    res = run.sweep(
        "omega",
        "omega",
        c.omega_sweep,
        base,
        fig="fig05_x_omega.png",
        title=f"x–ω bifurcation, q = {c.section5_q} (cf. Fig. 5)",
    )
    lo, hi = 7.0, 8.6
    variants = [(f"h={c.h}, t_end={c.t_end:g}", res)]
    for label, st in _variant_settings(run):
        variants.append((label, run.sweep(f"omega_{_slug(label)}", "omega", (lo, hi, c.sens_num), base, st)))
    plot_threshold_sensitivity(
        [(lab, v.values, v.classes()) for lab, v in variants],
        "omega",
        run.fig_dir / "sens_omega.png",
        f"ω onset sensitivity (q = {c.section5_q})",
    )
    on_np = rc.first_onset(res.values, res.classes(), False)
    on_ch = rc.first_onset(res.values, res.classes(), True)
    step = (c.omega_sweep[1] - c.omega_sweep[0]) / max(1, c.omega_sweep[2] - 1)
    det = [
        f"- sweep {c.omega_sweep[0]:g}–{c.omega_sweep[1]:g} rad/s, step {step:.3g}: "
        f"{format_range_classes(res.values, res.classes())}"
    ]
    for lab, v in variants:
        det.append(
            f"  - {lab}: first non-periodic ω = {_onset(rc.first_onset(v.values, v.classes(), False))}, "
            f"first chaotic ω = {_onset(rc.first_onset(v.values, v.classes(), True))}"
        )
    tol = max(0.1, 2 * step)
    if on_ch is not None and abs(on_ch - rc.PAPER_OMEGA_ONSET) <= tol:
        verdict = rc.REPRODUCES
    elif on_np is not None and abs(on_np - rc.PAPER_OMEGA_ONSET) <= tol:
        verdict = rc.PARTLY
    else:
        verdict = rc.DOES_NOT
    rows.append(
        Row(
            f"ω onset of chaos at 7.78 rad/s (Fig. 5, q = {c.section5_q})",
            "periodic at low ω; chaos from ω = 7.78; alleviated again at higher ω",
            f"first non-periodic ω = {_onset(on_np)}, first chaotic ω = {_onset(on_ch)} (step {step:.3g})",
            verdict,
            det,
        )
    )


def range_claims(run: ReportRunner, rows: list[Row]) -> dict[str, BifurcationResult]:
    c = run.cfg
    base = _section5_base().replace(q1=c.section5_q, q2=c.section5_q, omega=c.section5_omega)
    out = {}
    figs = {"k1": "fig06_x_k1.png", "k2": "fig07_x_k2.png", "c1": "fig08_x_c1.png", "c2": "fig09_x_c2.png"}
    for claim in rc.RANGE_CLAIMS:
        rng = getattr(c, claim.param)
        res = run.sweep(
            claim.param,
            claim.param,
            rng,
            base,
            fig=figs[claim.param],
            title=f"x–{claim.param} bifurcation, q = {c.section5_q}, ω = {c.section5_omega} "
            f"(cf. {claim.figure})",
        )
        out[claim.param] = res
        variants = [(f"h={c.h}, t_end={c.t_end:g}", res)]
        for label, st in _variant_settings(run):
            variants.append(
                (
                    label,
                    run.sweep(
                        f"{claim.param}_{_slug(label)}", claim.param, (rng[0], rng[1], c.sens_num), base, st
                    ),
                )
            )
        plot_threshold_sensitivity(
            [(lab, v.values, v.classes()) for lab, v in variants],
            claim.param,
            run.fig_dir / f"sens_{claim.param}.png",
            f"{claim.param} ranges sensitivity",
        )
        ag = rc.agreement(claim, res.values, res.classes())
        step = (rng[1] - rng[0]) / max(1, rng[2] - 1)
        det = [
            f"- sweep step {step:.4g}: {format_range_classes(res.values, res.classes())}",
            f"- {_parts(ag)}",
            "- sensitivity (coarser sweeps):",
        ]
        for lab, v in variants:
            a = rc.agreement(claim, v.values, v.classes())
            det.append(
                f"  - {lab}: agreement strict {_pct(a['strict'])}, criterion {_pct(a['criterion'])}; "
                f"{format_range_classes(v.values, v.classes())}"
            )
        lam = [r["lyapunov"] for r in res.results if r["lyapunov"] is not None]
        rows.append(
            Row(
                f"{claim.param} ranges ({claim.figure}, q = {c.section5_q}, ω = {c.section5_omega})",
                claim.text,
                f"agreement strict {_pct(ag['strict'])}, criterion {_pct(ag['criterion'])}, "
                f"escapes {ag['escapes']}/{ag['n']}; max λ {max(lam) if lam else float('nan'):+.4f}/s",
                rc.verdict_from(ag["strict"], ag["criterion"]),
                det,
            )
        )
    return out


def control_claims(run: ReportRunner, rows: list[Row]) -> None:
    """Section 5: the uncontrolled case is chaotic; the controlled parameters and the feedback (Eq. 12's
    offline gains K1, K2) make it periodic."""
    c = run.cfg
    base = _section5_base().replace(q1=c.section5_q, q2=c.section5_q, omega=c.section5_omega)
    r0 = _uncontrolled_claim(run, rows, base)
    _controlled_claim(run, rows, base)
    _feedback_claim(run, rows, base, r0)


def _uncontrolled_claim(run: ReportRunner, rows: list[Row], base: SuspensionParams) -> ClassifyResult:
    c = run.cfg
    r0, _ = run.case(base, "uncontrolled")
    det0 = [f"- y0=z0=0: {describe(r0)}, separation growth {separation_rate(r0)}"]
    for ic in c.ics[1:]:
        rr, _ = run.case(base, f"ic {ic}", ic=ic, separation=False)
        det0.append(f"- (y0, z0) = {ic}: {describe(rr)}")
    rows.append(
        Row(
            f"Paper parameters at q = {c.section5_q}, ω = {c.section5_omega} are chaotic (Sec. 5 start)",
            "chaotic (the case to be controlled)",
            describe(r0),
            rc.REPRODUCES
            if r0.cls == "chaotic"
            else (rc.PARTLY if r0.cls == "quasi-periodic" else rc.DOES_NOT),
            det0,
        )
    )
    return r0


def _controlled_claim(run: ReportRunner, rows: list[Row], base: SuspensionParams) -> None:
    c = run.cfg
    ctrl = base.replace(**rc.CONTROLLED)
    r1, case1 = run.case(ctrl, "controlled parameters")
    plot_case(
        case1, run.fig_dir / "fig10_controlled.png", "k1=13000, k2=-25000, c1=260, c2=-20 (cf. Fig. 10)"
    )
    det1 = [
        f"- y0=z0=0: {describe(r1)}, separation growth {separation_rate(r1)}, "
        f"amplitude {r1.amplitude_m:.4g} m"
        if r1.amplitude_m is not None
        else f"- {describe(r1)}"
    ]
    ok = rc.is_periodic(r1.cls)
    for ic in c.ics[1:]:
        rr, _ = run.case(ctrl, f"ic {ic}", ic=ic, separation=False)
        det1.append(f"- (y0, z0) = {ic}: {describe(rr)}")
        ok = ok and rc.is_periodic(rr.cls)
    rows.append(
        Row(
            "Controlled parameter set k1=13000, k2=-25000, c1=260, c2=-20 is periodic (Fig. 10)",
            "regular periodic ring, countable section points",
            describe(r1),
            rc.REPRODUCES if ok else (rc.PARTLY if rc.is_periodic(r1.cls) else rc.DOES_NOT),
            det1,
        )
    )


def _feedback_claim(run: ReportRunner, rows: list[Row], base: SuspensionParams, r0: ClassifyResult) -> None:
    from plant_sim.analysis.gains import gain_map, plot_gain_map

    c = run.cfg
    t0 = time.perf_counter()
    run.resumed += checkpoint_lines(run.data_dir / "gains" / "checkpoint.jsonl")
    gm = gain_map(
        base,
        linspace_values(*c.gains_K1),
        linspace_values(*c.gains_K2),
        run.settings(),
        run.data_dir / "gains",
        1,
        run.workers,
        run.scheduler,
        run.progress,
        figure=False,
    )
    plot_gain_map(
        gm, run.fig_dir / "fig11b_gain_map.png", f"K1 × K2 map, q = {c.section5_q}, ω = {c.section5_omega}"
    )
    run.timings["gains"] = time.perf_counter() - t0
    run.n_points += len(gm.results)
    run.census += [("gains", r["over"], r["class"], r["lyapunov"]) for r in gm.results]
    flat = [x for row in gm.classes for x in row]
    n_p1 = sum(x == "period-1" for x in flat)
    det2 = [f"- grid K1 {c.gains_K1}, K2 {c.gains_K2} (start, stop, num); classes {rc.count_classes(flat)}"]
    s = gm.suggestion
    if s is not None:
        r2, case2 = run.case(base.replace(K1=s["K1"], K2=s["K2"]), "feedback")
        plot_case(
            case2,
            run.fig_dir / "fig11_feedback.png",
            f"Variable feedback K1={s['K1']:g}, K2={s['K2']:g} (cf. Fig. 11)",
        )
        det2.append(
            f"- suggested (smallest gains, period-1 with a 1-cell margin): K1 = {s['K1']:g}, "
            f"K2 = {s['K2']:g}: {describe(r2)}, amplitude {s['amplitude_m']:.4g} m "
            f"(uncontrolled {r0.amplitude_m or float('nan'):.4g} m)"
        )
        computed = (
            f"period-1 in {n_p1}/{len(flat)} grid cells; smallest robust gains K1={s['K1']:g}, K2={s['K2']:g}"
        )
        verdict = rc.REPRODUCES if r2.cls == "period-1" else rc.PARTLY
    else:
        computed = f"period-1 in {n_p1}/{len(flat)} grid cells; no cell with a period-1 margin"
        verdict = rc.PARTLY if n_p1 else rc.DOES_NOT
    rows.append(
        Row(
            "Variable feedback (Eq. 12) gives single-period motion (Fig. 11)",
            "'appropriate' K1, K2 (values not given) make the motion period-1",
            computed,
            verdict,
            det2,
        )
    )

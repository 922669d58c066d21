"""The paper's claims (Sections 4.2 and 5) as data, and how a sweep is scored against them.

Two readings of each class claim are scored, because the paper's own criterion (countable vs.
uncountable Poincaré points) cannot separate chaos from quasi-periodic motion:

- ``strict``: the paper's "chaotic" must be our ``chaotic`` (positive Lyapunov exponent), and its
  "period-doubling"/periodic must be our ``period-N``;
- ``criterion``: the paper's "chaotic" is matched by any non-periodic class (``chaotic`` or
  ``quasi-periodic``: uncountable section points); periodic by ``period-N``.

``escape`` matches neither. Each reading is scored on the paper's chaotic part and its periodic part
separately and the smaller fraction counts (:func:`agreement`). Verdict: *reproduces* if the strict
agreement is ≥ 90 %; *partly* if the strict agreement is ≥ 60 % or the criterion agreement is ≥ 70 %;
otherwise *does not*.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

REPRODUCES = "reproduces"
PARTLY = "partly"
DOES_NOT = "does not"


@dataclass(frozen=True)
class RangeClaim:
    """Paper: chaotic on ``chaotic`` intervals of [lo, hi], periodic elsewhere in it."""

    param: str
    lo: float
    hi: float
    chaotic: tuple[tuple[float, float], ...]
    text: str
    figure: str

    def paper_chaotic(self, v: float) -> bool:
        return any(a <= v <= b for a, b in self.chaotic)


# Section 4.2 (Fig. 3) at ω = 8; Section 5.1 (Figs 6-9) at q = 0.98, ω = 7.78.
Q_CLAIM = RangeClaim("q", 0.5, 1.0, ((0.975, 1.0),),
                     "periodic (countable points, period-doubling) for q in 0.500-0.974, "
                     "chaotic for 0.976-1.000",
                     "Fig. 3")
K1_CLAIM = RangeClaim("k1", 12000.0, 20000.0, ((15700.0, 16190.0),),
                      "period-doubling on [12000, 15700) and (16190, 20000]; chaotic on [15700, 16190]",
                      "Fig. 6")
K2_CLAIM = RangeClaim("k2", -50000.0, -20000.0, ((-50000.0, -28800.0),),
                      "chaotic on [-50000, -28800]; period-doubling on [-28800, -20000]", "Fig. 7")
C1_CLAIM = RangeClaim("c1", 210.0, 500.0, ((210.0, 252.999),),
                      "chaotic on [210, 253); period-doubling on (253, 500]", "Fig. 8")
C2_CLAIM = RangeClaim("c2", -29.0, -5.0, ((-29.0, -23.001),),
                      "chaotic on [-29, -23); period-doubling from c2 = -23 up to -5", "Fig. 9")
RANGE_CLAIMS = (K1_CLAIM, K2_CLAIM, C1_CLAIM, C2_CLAIM)

PAPER_Q_THRESHOLD = (0.974, 0.976)
PAPER_OMEGA_ONSET = 7.78
PAPER_FIG4 = {0.6: "periodic", 0.974: "periodic", 0.976: "chaotic", 0.99: "chaotic", 0.997: "chaotic",
              1.0: "chaotic"}
CONTROLLED = {"k1": 13000.0, "k2": -25000.0, "c1": 260.0, "c2": -20.0}


def is_periodic(cls: str) -> bool:
    return cls.startswith("period-")


def non_periodic(cls: str) -> bool:
    return cls in ("chaotic", "quasi-periodic")


def agreement(claim: RangeClaim, values: Sequence[float], classes: Sequence[str]) -> dict[str, Any]:
    """How well our classes match the claim over the swept values inside the claim's range.

    Scored separately on the part the paper calls chaotic and on the part it calls periodic; the
    overall ``strict``/``criterion`` figure is the *smaller* of the two parts (both halves of a claim
    must hold: a sweep with no chaos at all cannot "agree" with a chaos claim just because most of the
    range is periodic). A part with no swept value is left out.
    """
    parts = {"chaotic": [0, 0, 0], "periodic": [0, 0, 0]}  # n, strict hits, criterion hits
    escapes = 0
    for v, c in zip(values, classes, strict=True):
        if not (claim.lo - 1e-9 <= v <= claim.hi + 1e-9):
            continue
        escapes += c == "escape"
        if claim.paper_chaotic(v):
            p = parts["chaotic"]
            p[1] += c == "chaotic"
            p[2] += non_periodic(c)
        else:
            p = parts["periodic"]
            p[1] += is_periodic(c)
            p[2] += is_periodic(c)
        p[0] += 1
    frac = {k: (None if n == 0 else (s_ / n, c_ / n)) for k, (n, s_, c_) in parts.items()}
    present = [f for f in frac.values() if f is not None]
    return {
        "n": sum(p[0] for p in parts.values()),
        "strict": min(f[0] for f in present) if present else None,
        "criterion": min(f[1] for f in present) if present else None,
        "chaotic_part": frac["chaotic"],
        "periodic_part": frac["periodic"],
        "escapes": escapes,
    }


def verdict_from(strict: float | None, criterion: float | None) -> str:
    if strict is not None and strict >= 0.9:
        return REPRODUCES
    if (strict is not None and strict >= 0.6) or (criterion is not None and criterion >= 0.7):
        return PARTLY
    return DOES_NOT


def upper_threshold(values: Sequence[float], classes: Sequence[str], strict: bool) -> float | None:
    """Smallest swept v such that every swept value ≥ v is chaotic (strict) or non-periodic; None if the
    top value is not."""
    pred = (lambda c: c == "chaotic") if strict else non_periodic
    order = sorted(range(len(values)), key=lambda i: values[i])
    out = None
    for i in reversed(order):
        if pred(classes[i]):
            out = float(values[i])
        else:
            break
    return out


def first_onset(values: Sequence[float], classes: Sequence[str], strict: bool) -> float | None:
    """Smallest swept value that is chaotic (strict) or non-periodic."""
    pred = (lambda c: c == "chaotic") if strict else non_periodic
    hits = [float(v) for v, c in sorted(zip(values, classes, strict=True)) if pred(c)]
    return hits[0] if hits else None


def count_classes(classes: Sequence[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for c in classes:
        key = "period-N" if is_periodic(c) else c
        out[key] = out.get(key, 0) + 1
    return out

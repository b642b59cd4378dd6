"""Verdicts on a claim, by rules stated once, in one vocabulary.

The words are ``reproduced``, ``not reproduced``, ``refuted``, ``tie`` and ``no evidence``;
``conditional`` only where a named condition (the contexts in which the claim holds and
those in which it fails) separates holding from failing.

A study checks a claim of the paper on many (problem, task) contexts. Each context gives
either a **comparison** of one method (the claim's subject) with the others on a figure
(:func:`compare`) or a **bound** that holds or not (``(context, holds)``). The rules:

* Two values are indistinguishable when they differ by at most the stated resolution
  ``max(abs_tol, rel_tol * |best|)``. In a comparison the subject **wins** when it is best
  and the runner-up is beyond the resolution, **ties** when it is within the resolution
  of the best (best or not), and **loses** otherwise.
* :func:`verdict_best` (the subject is best in every context): every context a win ->
  ``reproduced``; every context a tie -> ``tie``; every context a loss -> ``refuted``;
  no win at all (ties and losses) -> ``not reproduced`` (a "best" claim with no win is not
  reproduced, whatever the ties); wins beside ties or losses -> ``conditional``, whose
  ``condition`` names where the subject is strictly best, where it only ties and where it
  is beaten.
* :func:`verdict_bound` (a bound holds in every context): all hold -> ``reproduced``;
  none holds -> ``refuted``; else ``conditional`` with the condition naming where it holds
  and where it fails.
* :func:`verdict_fraction` (a bound over seeded samples of uncertain parameters): all
  samples hold -> ``reproduced``; none -> ``refuted``; else ``conditional`` when one sampled
  parameter separates holding from failing exactly (every sample on one side of a threshold
  holds, every sample on the other fails: the condition names the parameter and the
  threshold), and ``not reproduced`` otherwise, with the fraction that holds in the evidence.
* :func:`verdict_unmeasurable`: a claim whose threshold cannot be met in a regime (e.g. a
  settle threshold below that regime's error floor) -> ``no evidence``, with the reason.
* No comparison or check at all -> ``no evidence``. Missing evidence never makes a claim
  reproduced: with runs missing a verdict that would be ``reproduced`` or ``tie`` becomes
  ``not reproduced``, with the missing runs in the evidence.

The ``condition`` is empty exactly when the verdict is not ``conditional``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum


class Outcome(str, Enum):
    """The subject's outcome in one comparison."""

    WIN = "win"
    TIE = "tie"
    LOSS = "loss"

    def __str__(self) -> str:
        return self.value


VERDICTS = ("reproduced", "not reproduced", "refuted", "tie", "no evidence", "conditional")


@dataclass(frozen=True)
class Comparison:
    """One context of a "best" claim.

    Attributes:
        context: where (e.g. ``paper_sinusoid/tracking``).
        subject: the method the claim is about; subject_value its figure.
        best, best_value: the best method and its figure (the subject when it is best).
        runner_up, runner_up_value: the best of the others when the subject is best.
        resolution: the stated resolution of this comparison (same unit as the values).
        outcome: win, tie or loss (module rules).
    """

    context: str
    subject: str
    subject_value: float
    best: str
    best_value: float
    runner_up: str | None
    runner_up_value: float | None
    resolution: float
    outcome: Outcome

    def describe(self) -> str:
        """One line: the figures and the outcome."""
        if self.best == self.subject:
            other = (f", next {self.runner_up} {self.runner_up_value:.3g}"
                     if self.runner_up is not None else "")
            return f"{self.context}: {self.subject} best ({self.subject_value:.3g}{other}) [{self.outcome}]"
        return (f"{self.context}: best {self.best} ({self.best_value:.3g}), {self.subject} "
                f"{self.subject_value:.3g} [{self.outcome}]")


@dataclass(frozen=True)
class Verdict:
    """A claim's verdict: one of :data:`VERDICTS`, its condition (conditional only), evidence."""

    verdict: str
    condition: str
    evidence: str


def _finite(v: float | None) -> bool:
    return v is not None and math.isfinite(v)


def compare(values: Mapping[str, float | None], subject: str, *, higher_better: bool,
            abs_tol: float = 0.0, rel_tol: float = 0.0, context: str = "") -> Comparison | None:
    """The subject against the others on one figure; None if the subject has no finite value.

    Args:
        values: method -> figure (None or non-finite values are left out).
        subject: the method the claim is about.
        higher_better: whether a larger figure is better.
        abs_tol: absolute resolution (e.g. a discretisation floor).
        rel_tol: relative resolution; the resolution is ``max(abs_tol, rel_tol * |best|)``.
        context: where, for the evidence.
    """
    vals = {m: float(v) for m, v in values.items() if _finite(v)}  # type: ignore[arg-type]
    if subject not in vals:
        return None
    order = sorted(vals, key=lambda m: -vals[m] if higher_better else vals[m])
    best = order[0]
    if vals[best] == vals[subject]:
        best = subject  # an exact tie for first place counts the subject as best
    res = max(abs_tol, rel_tol * abs(vals[best]))
    others = [m for m in order if m != subject]
    if best == subject:
        runner = others[0] if others else None
        rv = vals[runner] if runner is not None else None
        outcome = Outcome.TIE if rv is not None and abs(rv - vals[subject]) <= res else Outcome.WIN
    else:
        runner, rv = None, None
        outcome = Outcome.TIE if abs(vals[subject] - vals[best]) <= res else Outcome.LOSS
    return Comparison(context, subject, vals[subject], best, vals[best], runner, rv, res, outcome)


def _join(items: Sequence[str], limit: int = 8) -> str:
    items = list(items)
    more = f" and {len(items) - limit} more" if len(items) > limit else ""
    return ", ".join(items[:limit]) + more


def _with_missing(verdict: str, condition: str, evidence: str,
                  missing: Sequence[str]) -> tuple[str, str, str]:
    if not missing:
        return verdict, condition, evidence
    miss = f"runs missing: {_join(missing)}"
    if verdict in ("reproduced", "tie"):
        return "not reproduced", "", f"{verdict} on the runs present only; {miss}; {evidence}"
    return verdict, condition, f"{miss}; {evidence}"


def verdict_best(comparisons: Sequence[Comparison], missing: Sequence[str] = ()) -> Verdict:
    """Verdict on "the subject is best in every context" (module rules)."""
    comps = list(comparisons)
    if not comps:
        why = f"; runs missing: {_join(missing)}" if missing else ""
        return Verdict("no evidence", "", f"no comparison could be made{why}")
    by = {o: [c.context for c in comps if c.outcome is o] for o in Outcome}
    n = len(comps)
    if len(by[Outcome.WIN]) == n:
        verdict, cond = "reproduced", ""
    elif len(by[Outcome.TIE]) == n:
        verdict, cond = "tie", ""
    elif len(by[Outcome.LOSS]) == n:
        verdict, cond = "refuted", ""
    elif not by[Outcome.WIN]:
        verdict, cond = "not reproduced", ""
    else:
        parts = []
        if by[Outcome.WIN]:
            parts.append(f"strictly best on {_join(by[Outcome.WIN])}")
        if by[Outcome.TIE]:
            parts.append(f"tied on {_join(by[Outcome.TIE])}")
        if by[Outcome.LOSS]:
            parts.append(f"beaten on {_join(by[Outcome.LOSS])}")
        verdict, cond = "conditional", "; ".join(parts)
    plural = {Outcome.WIN: "wins", Outcome.TIE: "ties", Outcome.LOSS: "losses"}
    counts = ", ".join(f"{len(by[o])} {o.value if len(by[o]) == 1 else plural[o]}" for o in Outcome)
    evidence = f"{counts} of {n} comparisons: " + "; ".join(c.describe() for c in comps)
    return Verdict(*_with_missing(verdict, cond, evidence, missing))


def verdict_bound(checks: Sequence[tuple[str, bool]], missing: Sequence[str] = (),
                  detail: Mapping[str, str] | None = None) -> Verdict:
    """Verdict on "a bound holds in every context": ``checks`` are (context, holds) pairs.

    ``detail`` maps a context to a figure shown in the evidence (e.g. ``"36.2 mm"``).
    """
    checks = list(checks)
    detail = dict(detail or {})
    if not checks:
        why = f"; runs missing: {_join(missing)}" if missing else ""
        return Verdict("no evidence", "", f"no run could be checked{why}")
    ok = [c for c, h in checks if h]
    bad = [c for c, h in checks if not h]
    if not bad:
        verdict, cond = "reproduced", ""
    elif not ok:
        verdict, cond = "refuted", ""
    else:
        verdict, cond = "conditional", f"holds on {_join(ok)}; fails on {_join(bad)}"
    show = [f"{c} {detail[c]}" if c in detail else c for c in bad]
    evidence = (f"holds in {len(ok)} of {len(checks)}"
                + (f"; fails: {'; '.join(show)}" if bad else ""))
    return Verdict(*_with_missing(verdict, cond, evidence, missing))


def verdict_unmeasurable(reason: str) -> Verdict:
    """``no evidence``: the claim's threshold cannot be met in this regime; ``reason`` says why."""
    return Verdict("no evidence", "", reason)


def separating_condition(holds: Sequence[bool], values: Mapping[str, Sequence[float]]) -> str | None:
    """A one-parameter threshold that separates holding from failing samples exactly, or None.

    ``values`` maps a parameter name to its value in each sample. The condition reads
    ``"holds iff <name> <= x"`` (or ``>=``), x halfway between the last holding and the
    first failing sample; the first parameter (in ``values``' order) that separates wins.
    """
    h = [bool(b) for b in holds]
    if all(h) or not any(h):
        return None
    for name, vals in values.items():
        v = [float(x) for x in vals]
        hold_v = [x for x, b in zip(v, h) if b]
        fail_v = [x for x, b in zip(v, h) if not b]
        if max(hold_v) < min(fail_v):
            return f"holds iff {name} <= {(max(hold_v) + min(fail_v)) / 2:.4g}"
        if min(hold_v) > max(fail_v):
            return f"holds iff {name} >= {(min(hold_v) + max(fail_v)) / 2:.4g}"
    return None


def verdict_fraction(holds: Sequence[bool], values: Mapping[str, Sequence[float]] | None = None,
                     what: str = "samples") -> Verdict:
    """Verdict on a bound over seeded samples (module rules); ``values``: the sampled parameters."""
    h = [bool(b) for b in holds]
    if not h:
        return Verdict("no evidence", "", f"no {what}")
    k, n = sum(h), len(h)
    evidence = f"holds in {k} of {n} {what} ({100.0 * k / n:.0f} %)"
    if k == n:
        return Verdict("reproduced", "", evidence)
    if k == 0:
        return Verdict("refuted", "", evidence)
    cond = separating_condition(h, values or {})
    if cond is not None:
        return Verdict("conditional", cond, evidence)
    return Verdict("not reproduced", "",
                   evidence + "; no single sampled parameter separates holding from failing")

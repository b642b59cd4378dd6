"""Controller parameters: the RCM error form, the QP (22) weights and Table I's presets.

One road for every parameter: a problem carries a :class:`RcmForm` and two frozen
:class:`Weights` (``problem.qp_params`` for the VPRNN/QP families, ``problem.rnn_params``
for the RNN of Jin et al.), and every method reads them from the problem. A study or a
user changes them on the problem (``problem.with_(qp_params=w.replace(h0=0.0))``), never
through a method option that could silently contradict the problem.

Table I (DESIGN §2.8):

* VPRNN row: h0 = 0.1, h1 = 10, h2 = 50, h3 = 30, h4 = 30, k1 = 5, k2 = 5, beta = 1e3;
* RNN row (Jin et al. [11]): h0 = 0.01, h1 = 0.01, h2 = 1, h4 = 1, k1 = 5, beta = 1e3,
  lambda = 0.5. It gives no h3 and no k2 (the RNN has no RCM task): they stay ``None``.

The Cartesian/null-space stiffness and damping gains (K_X, D_X, K_N, D_N, K_N2, K_D2)
belong to the real robot's torque-level compliance controller (:class:`Compliance`).
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from enum import Enum
from typing import Any

import numpy as np

from toolkit.core.exceptions import ProblemError


class RcmForm(str, Enum):
    """The RCM error of the task T2 (DESIGN §2.2).

    ``TANGENT`` (default): the two components of (r_rcm - r_flange) along the flange x and
    y axes, full rank. ``PAPER``: the 3-D form of eq. (2), rank 2 on the shaft.
    """

    TANGENT = "tangent"
    PAPER = "paper"

    def __str__(self) -> str:
        return self.value

    def __format__(self, spec: str) -> str:
        return format(self.value, spec)

    @classmethod
    def parse(cls, value: str | RcmForm) -> RcmForm:
        """The form named ``value``.

        Raises:
            ProblemError: not a form name (the message lists the allowed ones).
        """
        try:
            return cls(value)
        except ValueError:
            raise ProblemError(f"unknown RCM form '{value}'; allowed: "
                               f"{', '.join(f.value for f in cls)}") from None


#: The QP weights and feedback gains in the order of the tick Function's parameter vector.
WEIGHT_KEYS = ("h0", "h1", "h2", "h3", "h4", "k1", "k2")
#: What the T3 task maximises: ``mu = sqrt(det(J J^T))`` (the paper's, default) or ``mu_rcm``,
#: the manipulability left under the RCM constraint (:mod:`toolkit.model.kinematics`).
T3_OBJECTIVES = ("mu", "mu_rcm")


@dataclass(frozen=True)
class Weights:
    """Weights of the QP (22), feedback gains of eq. (20) and the network gains.

    Attributes:
        h0: manipulability (T3) weight; h1: joint-velocity regularisation; h2: tracking
            (T1) weight; h3: RCM (T2) weight (None: not given, as in Table I's RNN row);
        h4: the paper's fourth weight (kept for Table I; unused by the reduced QP).
        k1 [1/s]: tracking feedback gain; k2 [1/s]: RCM feedback gain (None: not given).
        beta: network gain of the VPRNN/ZNN/RNN dynamics.
        lam: projection step lambda of the RNN of Jin et al. (None where unused).
        t3: the T3 objective, one of :data:`T3_OBJECTIVES` (``mu``: the paper's).
    """

    h0: float
    h1: float
    h2: float
    h3: float | None
    h4: float
    k1: float
    k2: float | None
    beta: float = 1.0e3
    lam: float | None = None
    t3: str = "mu"

    def __post_init__(self) -> None:
        if self.t3 not in T3_OBJECTIVES:
            raise ProblemError(f"unknown T3 objective '{self.t3}'; allowed: {', '.join(T3_OBJECTIVES)}")

    def vector(self) -> np.ndarray:
        """(7,) the weights h0..h4, k1, k2 in :data:`WEIGHT_KEYS` order (None as 0)."""
        return np.array([0.0 if (v := getattr(self, k)) is None else float(v) for k in WEIGHT_KEYS])

    def replace(self, **changes: Any) -> Weights:
        """A copy with some values replaced (``lambda`` may be spelled as in the files)."""
        if "lambda" in changes:
            changes["lam"] = changes.pop("lambda")
        bad = sorted(set(changes) - {f.name for f in fields(self)})
        if bad:
            raise ProblemError(f"unknown parameter(s) {', '.join(bad)}; allowed: "
                               f"{', '.join(PARAM_KEYS)}, t3")
        return replace(self, **changes)

    def as_dict(self) -> dict[str, float | None]:
        """The values by their file names (``lambda``, not ``lam``; ``t3`` only when not ``mu``)."""
        d = asdict(self)
        d["lambda"] = d.pop("lam")
        if d["t3"] == "mu":
            del d["t3"]
        return d


#: Parameter names as problem files spell them.
PARAM_KEYS = (*WEIGHT_KEYS, "beta", "lambda")


@dataclass(frozen=True)
class Compliance:
    """Table I's torque-level compliance gains of the real robot's controller.

    K_X [N/m], D_X [N s/m]: tip (T1); K_N, D_N: RCM (T2) in the null space of T1;
    K_N2 [N m/rad], K_D2 [N m s/rad]: joint level (T3) in the null space of both; one per
    joint: the defaults (Table I) are for 7-joint arms, another arm needs its own (the
    dynamics layer refuses gains of the wrong length).
    """

    K_X: tuple[float, ...] = (3000.0, 3000.0, 3000.0)
    D_X: tuple[float, ...] = (30.0, 30.0, 30.0)
    K_N: tuple[float, ...] = (800.0, 800.0, 800.0)
    D_N: tuple[float, ...] = (10.0, 10.0, 10.0)
    K_N2: tuple[float, ...] = field(default=(80.0, 120.0, 60.0, 30.0, 20.0, 10.0, 10.0))
    K_D2: tuple[float, ...] = field(default=(6.0, 10.0, 5.0, 3.0, 2.0, 1.0, 1.0))

    def as_dict(self) -> dict[str, list[float]]:
        """JSON-ready values."""
        return {k: list(v) for k, v in asdict(self).items()}


PRESETS: dict[str, Weights] = {
    # Table I, VPRNN row.
    "vprnn": Weights(h0=0.1, h1=10.0, h2=50.0, h3=30.0, h4=30.0, k1=5.0, k2=5.0, beta=1.0e3),
    # Table I, RNN (Jin et al. [11]) row: no h3, no k2 (no RCM task).
    "rnn": Weights(h0=0.01, h1=0.01, h2=1.0, h3=None, h4=1.0, k1=5.0, k2=None, beta=1.0e3, lam=0.5),
}


def preset(name: str, **overrides: Any) -> Weights:
    """Preset ``name`` with ``overrides`` applied.

    Raises:
        ProblemError: unknown preset or override key (the message lists the valid ones).
    """
    if name not in PRESETS:
        close = difflib.get_close_matches(name, list(PRESETS), n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise ProblemError(f"unknown preset '{name}'{hint}; available: {', '.join(PRESETS)}")
    return PRESETS[name].replace(**overrides)


def weights_from(mapping: Mapping[str, Any], base: Weights | None = None) -> Weights:
    """Weights from a mapping of file names (``h0``, ..., ``lambda``) over ``base``."""
    return (base or PRESETS["vprnn"]).replace(**dict(mapping))

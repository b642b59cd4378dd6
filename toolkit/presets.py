"""Controller parameter presets of the paper's Table I, selectable by name with overrides.

The QP (22) weights ``h0..h4``, feedback gains ``k1, k2`` (eq. 20) and the network gain
``beta`` are what the kinematic layer uses. The Cartesian/null-space stiffness and damping
gains (K_X, D_X, K_N, D_N, K_N2, K_D2) belong to the real robot's torque-level compliance
controller; they are kept here for a later dynamics layer and are not used by rcmkit today.
"""

from __future__ import annotations

from typing import Any

_COMPLIANCE = {
    "K_X": [3000.0, 3000.0, 3000.0],
    "D_X": [30.0, 30.0, 30.0],
    "K_N": [800.0, 800.0, 800.0],
    "D_N": [10.0, 10.0, 10.0],
    "K_N2": [80.0, 120.0, 60.0, 30.0, 20.0, 10.0, 10.0],
    "K_D2": [6.0, 10.0, 5.0, 3.0, 2.0, 1.0, 1.0],
}

PRESETS: dict[str, dict[str, Any]] = {
    # Table I, VPRNN row.
    "vprnn": {
        "h0": 0.1, "h1": 10.0, "h2": 50.0, "h3": 30.0, "h4": 30.0,
        "k1": 5.0, "k2": 5.0, "beta": 1.0e3, **_COMPLIANCE,
    },
    # Table I, RNN (Jin et al. [11]) row. Table I gives no h3 and no k2 for the RNN (it has
    # no RCM task); rnn-jin-rcm uses h3 = h2 and k2 = k1, stated in its metadata.
    "rnn": {
        "h0": 0.01, "h1": 0.01, "h2": 1.0, "h4": 1.0, "k1": 5.0, "beta": 1.0e3,
        "lambda": 0.5, **_COMPLIANCE,
    },
}

NUMERIC_KEYS = ("h0", "h1", "h2", "h3", "h4", "k1", "k2", "beta", "lambda")


def preset(name: str, **overrides: Any) -> dict[str, Any]:
    """A copy of preset ``name`` with ``overrides`` applied.

    Raises:
        KeyError: unknown preset or override key (the message lists the valid ones).
    """
    if name not in PRESETS:
        raise KeyError(f"unknown preset '{name}'; available: {', '.join(PRESETS)}")
    p = dict(PRESETS[name])
    allowed = set(NUMERIC_KEYS) | set(_COMPLIANCE)
    for k, v in overrides.items():
        if k not in allowed:
            raise KeyError(f"unknown parameter '{k}'; allowed: {', '.join(sorted(allowed))}")
        p[k] = v
    return p

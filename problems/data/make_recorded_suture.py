"""Generate ``recorded_suture.csv``: a SYNTHETIC suturing-like tip motion (not a recording).

The motion, in a tracker-like frame and in millimetres, sampled at 100 Hz for 20 s:

* a small loop (the needle's bite): a 6 mm x 4 mm ellipse traversed every 2.5 s,
  tilted so that the tip dips 3 mm into the tissue at the bottom of each loop;
* a drift of 12 mm along the wound (x) over the 20 s (one stitch after the other),
  eased in and out so that the drift's velocity is zero at both ends;
* light white measurement noise, sigma = 0.02 mm, seeded (``SEED``), so that the
  problem's least-squares smoothing has something to remove.

Run ``python problems/data/make_recorded_suture.py`` to regenerate the CSV bit for bit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

SEED = 18
RATE_HZ = 100.0
DURATION_S = 20.0
LOOP_PERIOD_S = 2.5
NOISE_MM = 0.02
OUT = Path(__file__).resolve().with_name("recorded_suture.csv")


def suture(t: np.ndarray) -> np.ndarray:
    """The noise-free path (n, 3) [mm] at times ``t`` [s]; starts at the origin."""
    w = 2 * np.pi / LOOP_PERIOD_S
    s = t / DURATION_S
    drift = 12.0 * (s - np.sin(2 * np.pi * s) / (2 * np.pi))  # smooth 0 -> 12 mm
    x = drift + 3.0 * np.sin(w * t)
    y = 2.0 * (1.0 - np.cos(w * t))
    z = -1.5 * (1.0 - np.cos(w * t))
    return np.column_stack([x, y, z])


def main() -> None:
    """Write the CSV with a header that labels it as generated."""
    t = np.round(np.arange(int(round(DURATION_S * RATE_HZ)) + 1) / RATE_HZ, 10)
    rng = np.random.default_rng(SEED)
    xyz = suture(t) + rng.normal(0.0, NOISE_MM, (t.size, 3))
    lines = [
        "# GENERATED, SYNTHETIC data: a suturing-like tip motion made by",
        "# problems/data/make_recorded_suture.py (not a recording of a real instrument).",
        f"# {RATE_HZ:g} Hz, {DURATION_S:g} s; loop 6 x 4 mm every {LOOP_PERIOD_S:g} s, 3 mm dip,",
        f"# 12 mm drift along x; white noise sigma = {NOISE_MM:g} mm, seed {SEED}.",
        "# Units: t [s], x, y, z [mm] in the generator's frame.",
        "t,x,y,z",
    ]
    lines += [f"{ti:.2f},{x:.4f},{y:.4f},{z:.4f}" for ti, (x, y, z) in zip(t, xyz, strict=True)]
    OUT.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {OUT} ({t.size} samples)")


if __name__ == "__main__":
    main()

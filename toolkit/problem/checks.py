"""Checks that a problem is possible before any tick runs: the arm's reach, and memory.

* **Reach.** :func:`arm_reach` bounds every reachable tool point by a sphere (centre: the
  first point of the chain fixed in the world; radius: the remaining link lengths, the
  flange and tool offsets and the tool length, an upper bound by the triangle inequality).
  :func:`check_reachable` samples the desired tip path X_d(t) over the horizon and refuses
  a path or a trocar outside that sphere, a tip farther than the tool length from the
  trocar (a straight tool through the trocar reaches no farther), or a tip closer than
  :data:`MIN_TROCAR_TIP_DISTANCE` to it (the tool must pass through the trocar).
* **Memory.** A closed-loop run keeps every state; :func:`check_run_memory` refuses a
  horizon whose estimate (:func:`run_memory_estimate`) exceeds the memory available now.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from toolkit.model.robot import Robot
from toolkit.problem.validators import problem_error

if TYPE_CHECKING:
    from toolkit.problem.problem import Problem

#: Smallest allowed tip-to-trocar distance along the path [m].
MIN_TROCAR_TIP_DISTANCE = 1.0e-3

#: Peak memory of a closed-loop run per control tick [bytes] (every state, command, metric
#: and tick record is kept; measured with tracemalloc on a vprnn run: about 2.1 kB).
RUN_BYTES_PER_TICK = 2500


def arm_reach(robot: Robot) -> tuple[np.ndarray, float]:
    """A sphere that contains every reachable tool point: centre (3,) [m] and radius [m].

    The centre is the first point of the chain fixed in the world: the first joint's
    origin, moved to the second joint's origin when that offset lies along the first
    axis (the LWR4+ and Panda shoulders). The radius is the sum of the remaining link
    offsets, the flange offset, the tool offset |tool_offset| (flange -> shaft start) and
    the tool length (an upper bound, exact for a straight arm).
    """
    chain = robot.chain
    T0 = chain[0].placement
    center = T0[:3, 3].copy()
    lengths = [float(np.linalg.norm(c.placement[:3, 3])) for c in chain[1:]]
    t1 = chain[1].placement[:3, 3]
    if np.linalg.norm(np.cross(t1, chain[0].axis)) < 1e-12:
        center = center + T0[:3, :3] @ t1
        lengths = lengths[1:]
    radius = (sum(lengths) + float(np.linalg.norm(robot.flange_placement[:3, 3]))
              + float(np.linalg.norm(robot.tool_offset)) + robot.tool_length)
    return center, float(radius)



def check_reachable(problem: Problem, path: str | None = None, n_samples: int = 2001) -> None:
    """Check that the desired tip path and the trocar are geometrically possible.

    Over a uniform grid of ``n_samples`` times on [0, duration] (plus every tick when
    fewer): the desired tip stays inside the arm's reach sphere (:func:`arm_reach`), the
    trocar is inside it too, and the tip stays between ``MIN_TROCAR_TIP_DISTANCE`` and the
    tool length from the trocar (a straight tool through the trocar reaches no farther).

    Raises:
        ProblemError: naming the violated field, the time and the distances.
    """
    # A coordinate near the largest double (1e308) makes a distance overflow to inf, which
    # is beyond any reach: the check refuses it without numpy's overflow warning.
    with np.errstate(over="ignore", invalid="ignore"):
        _check_reachable(problem, path, n_samples)


def _check_reachable(problem: Problem, path: str | None, n_samples: int) -> None:
    center, radius = arm_reach(problem.robot)
    L = problem.robot.tool_length
    n = min(n_samples, problem.n_ticks + 1)
    times = np.linspace(0.0, problem.duration, max(n, 2))
    X = problem.trajectory.sample(times)  # (n, 3)
    if not np.all(np.isfinite(X)):
        raise problem_error("the desired path is not finite", path, "trajectory")
    d_base = np.linalg.norm(X - center, axis=1)
    k = int(np.argmax(d_base))
    if d_base[k] > radius:
        raise problem_error(f"desired tip at t = {times[k]:.3f} s is {d_base[k]:.3f} m from the arm's base "
                            f"{np.round(center, 4).tolist()}, beyond its reach of {radius:.3f} m "
                            "(links + tool); move center or shrink the path", path, "trajectory")
    d_rcm_base = float(np.linalg.norm(problem.r_rcm - center))
    if d_rcm_base > radius:
        raise problem_error(f"trocar is {d_rcm_base:.3f} m from the arm's base, beyond its reach of "
                            f"{radius:.3f} m", path, "trocar")
    d_tip = np.linalg.norm(X - problem.r_rcm, axis=1)
    k = int(np.argmax(d_tip))
    if d_tip[k] > L:
        raise problem_error(f"desired tip at t = {times[k]:.3f} s is {d_tip[k]:.3f} m from the trocar, "
                            f"farther than tool_length = {L} m: a tool through the trocar cannot reach it",
                            path, "trocar")
    k = int(np.argmin(d_tip))
    if d_tip[k] < MIN_TROCAR_TIP_DISTANCE:
        raise problem_error(f"desired tip at t = {times[k]:.3f} s is {d_tip[k] * 1e3:.2f} mm from the "
                            f"trocar; it must stay at least {MIN_TROCAR_TIP_DISTANCE * 1e3:.0f} mm inside "
                            "the body", path, "trocar")



def run_memory_estimate(n_ticks: float) -> float:
    """Estimated peak memory [bytes] of a closed-loop run of ``n_ticks`` control ticks."""
    return float(n_ticks) * RUN_BYTES_PER_TICK


def available_memory() -> int | None:
    """Memory available to a new run [bytes] (``MemAvailable`` of /proc/meminfo), or None."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None



def check_run_memory(n_ticks: float, path: str | None) -> None:
    """Refuse a run of ``n_ticks`` ticks that needs more memory than is available now.

    Raises:
        ProblemError: on ``problem.duration``, with both sizes in GiB.
    """
    need = run_memory_estimate(n_ticks)
    have = available_memory()
    if have is not None and need > have:
        raise problem_error(f"a run of duration / dt = {n_ticks:.3g} ticks needs about "
                            f"{need / 2**30:.1f} GiB of memory, more than the "
                            f"{have / 2**30:.1f} GiB available here; shorten duration or "
                            "raise dt", path, "problem.duration")

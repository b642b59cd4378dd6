"""Problems (scenarios): TOML files validated on load into a :class:`Problem`.

A problem gives the robot (and tool length), the initial configuration q0, the trocar
point (absolute, or on the shaft at a distance from the tip at q0), the desired tip
trajectory, duration and time step, joint limits and the gain alpha of the position-limit
velocity bound, the controller parameters (Table I presets by name, with overrides),
the RCM error form, and an optional seeded random perturbation of the start.

Every validation failure raises :class:`toolkit.core.exceptions.ProblemError` with one line
naming the file, the field and what is allowed. Checked, in order:

1. the file: exists, is UTF-8 TOML, is not empty;
2. the structure: every section and key known (a typo gets the nearest valid name), every
   required key present, every value of the right type (numbers are TOML ints or floats,
   never booleans or strings; NaN and inf are rejected), every array of the right length;
3. the values: positive dt <= duration, positive tool length, limits ordered, q0 inside the
   limits, known robot, trajectory kind and preset, the kind's own parameters only, every
   value within the bounds of :mod:`toolkit.problem.bounds`;
4. the geometry: the desired tip path stays inside the arm's reach sphere (centre: the
   first point fixed in the world, e.g. the LWR shoulder; radius: the remaining link
   lengths plus the tool), the trocar too, and the tip stays between 1 mm and the tool
   length from the trocar over the whole horizon (the tool must pass through the trocar).

One concept per module:

* :mod:`~toolkit.problem.validators`: the value validators of the file's types;
* :mod:`~toolkit.problem.schema`: the pydantic schema, one model per section;
* :mod:`~toolkit.problem.problem`: the :class:`Problem` dataclass and its JSON record;
* :mod:`~toolkit.problem.load`: loading a name or a file, ``--set`` overrides;
* :mod:`~toolkit.problem.sections`: the section builders (step 3);
* :mod:`~toolkit.problem.checks`: the reach and memory checks (step 4);
* :mod:`~toolkit.problem.bounds`: the physical bounds and why;
* :mod:`~toolkit.problem.dynamics`: the ``[dynamics]`` settings and the plant configuration.

This package re-exports the public names, so ``from toolkit.problem import load_problem``
keeps working.
"""

from __future__ import annotations

from toolkit.problem.bounds import (
    MAX_ALPHA_DT,
    MAX_DT,
    MAX_DYNAMICS_VALUE,
    MAX_FEEDBACK_DT,
    MAX_GAIN,
    MAX_JOINT_ANGLE,
    MAX_JOINT_SPEED,
    MAX_NAME_CHARS,
    MAX_PROBLEM_FILE_BYTES,
    MAX_TICKS,
    MAX_TOOL_LENGTH,
    MIN_DT,
    MIN_TICKS_PER_PERIOD,
)
from toolkit.problem.checks import (
    MIN_TROCAR_TIP_DISTANCE,
    RUN_BYTES_PER_TICK,
    arm_reach,
    available_memory,
    check_reachable,
    run_memory_estimate,
)
from toolkit.problem.load import (
    PROBLEMS_DIR,
    apply_overrides,
    list_problems,
    load_problem,
    parse_override,
    problem_from_dict,
    problem_path,
)
from toolkit.problem.problem import PAPER_FORM_MIN_JOINTS, Problem, limits_from_meta
from toolkit.problem.schema import ProblemFile
from toolkit.problem.sections import KIND_PARAMS, PLACEMENTS, ROTATION_TOL

__all__ = [
    "KIND_PARAMS", "MAX_ALPHA_DT", "MAX_DT", "MAX_DYNAMICS_VALUE", "MAX_FEEDBACK_DT", "MAX_GAIN",
    "MAX_JOINT_ANGLE", "MAX_JOINT_SPEED", "MAX_NAME_CHARS", "MAX_PROBLEM_FILE_BYTES", "MAX_TICKS",
    "MAX_TOOL_LENGTH", "MIN_DT",
    "MIN_TICKS_PER_PERIOD", "MIN_TROCAR_TIP_DISTANCE", "PAPER_FORM_MIN_JOINTS", "PLACEMENTS",
    "PROBLEMS_DIR", "ROTATION_TOL", "RUN_BYTES_PER_TICK", "Problem", "ProblemFile",
    "apply_overrides", "arm_reach", "available_memory", "check_reachable", "limits_from_meta",
    "list_problems", "load_problem", "parse_override", "problem_from_dict", "problem_path",
    "run_memory_estimate",
]

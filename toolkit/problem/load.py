"""Loading a problem: a name or a file, the TOML text, ``--set`` overrides, then validation.

:func:`load_problem` resolves a name of a shipped problem or a path (:func:`problem_path`),
reads the file (it must exist, be UTF-8 TOML and not be empty), applies dotted-key
overrides (:func:`apply_overrides`; the command line's ``--set KEY=VALUE``, parsed by
:func:`parse_override`) and hands the dict to :func:`problem_from_dict`, which validates it
in the order of the package docstring: the schema (:mod:`toolkit.problem.schema`), each
section (:mod:`toolkit.problem.sections`), then the geometry
(:func:`toolkit.problem.checks.check_reachable`).
"""

from __future__ import annotations

import copy
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from toolkit.core.files import check_file_size
from toolkit.core.params import RcmForm
from toolkit.core.resources import problems_dir
from toolkit.core.values import describe_value
from toolkit.model.kinematics import Kinematics
from toolkit.problem.bounds import MAX_PROBLEM_FILE_BYTES
from toolkit.problem.checks import check_reachable
from toolkit.problem.problem import Problem
from toolkit.problem.schema import parse_problem_file
from toolkit.problem.sections import (
    build_dynamics,
    build_limits,
    build_params,
    build_robot,
    build_start,
    build_trajectory,
    build_trocar,
    check_periods,
    check_time,
    perturb_start,
)
from toolkit.problem.validators import did_you_mean, problem_error

#: The shipped problem files ``<name>.toml`` (inside the installed package).
PROBLEMS_DIR = problems_dir()


def list_problems() -> list[str]:
    """Names of the shipped problems (the ``*.toml`` files of :data:`PROBLEMS_DIR`)."""
    return sorted(p.stem for p in PROBLEMS_DIR.glob("*.toml"))


def problem_path(name_or_path: str | Path) -> Path:
    """Resolve a problem argument: a file path, or the name of a shipped problem.

    A path is tried from the working directory first. A shipped problem is found by its
    name (``circle``) or, when no such file exists from the working directory, by the
    path it has in the repository (``problems/circle.toml``), so that command works from
    anywhere, installed or not. An unresolved argument is returned as given.
    """
    p = Path(name_or_path)
    if p.is_file():
        return p
    cands = [PROBLEMS_DIR / f"{name_or_path}.toml"]
    if not p.is_absolute() and len(p.parts) == 2 and p.parts[0] == "problems":
        cands.append(PROBLEMS_DIR / p.name)
    for cand in cands:
        if cand.is_file():
            return cand
    return p


def load_problem(name_or_path: str | Path,
                 overrides: Mapping[str, Any] | Sequence[str] | None = None) -> Problem:
    """Load and validate a problem TOML file (or a name from ``problems/``).

    Args:
        name_or_path: a file path or the name of a shipped problem.
        overrides: dotted TOML keys and values applied to the file before validation,
            as a mapping (``{"problem.duration": 1.0}``) or ``KEY=VALUE`` strings (the
            command line's ``--set``, VALUE in TOML syntax); validated exactly like the file.

    Raises:
        ProblemError: one line naming the file, the field and what is allowed; also when
            the memory runs out while loading (inputs too large for this machine).
    """
    try:
        return _load_problem(name_or_path, overrides)
    except MemoryError:
        raise problem_error("not enough memory to load this problem (its inputs are too large "
                            "for this machine)", str(problem_path(name_or_path))) from None


def _load_problem(name_or_path: str | Path,
                  overrides: Mapping[str, Any] | Sequence[str] | None) -> Problem:
    path = problem_path(name_or_path)
    spath = str(path)
    if not path.is_file():
        avail = list_problems()
        hint = did_you_mean(str(name_or_path), avail)
        raise problem_error(f"no such problem file or name; {hint}problems: {', '.join(avail)}", spath)
    try:
        check_file_size(path, MAX_PROBLEM_FILE_BYTES)
    except ValueError as e:
        raise problem_error(f"{e} for a problem file (a few kB of TOML)", spath) from None
    except OSError as e:
        raise problem_error(f"cannot read the file ({e.strerror})", spath) from None
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        raise problem_error(f"not a UTF-8 text file (byte {e.start}); a problem file is TOML",
                            spath) from None
    except OSError as e:
        raise problem_error(f"cannot read the file ({e.strerror})", spath) from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise problem_error(f"not valid TOML ({e})", spath) from None
    except RecursionError:
        raise problem_error("not a usable problem file: its tables or arrays are nested too deeply",
                            spath) from None
    if not raw:
        raise problem_error("file is empty; a problem needs [problem], [start], [trocar], [trajectory] "
                            "(copy problems/paper_sinusoid.toml)", spath)
    if overrides:
        raw = apply_overrides(raw, overrides, spath)
    return problem_from_dict(raw, path=spath)


def parse_override(item: str, path: str | None = None) -> tuple[str, Any]:
    """``KEY=VALUE`` (``--set``) as (dotted key, value); VALUE is TOML, else a bare string.

    Raises:
        ProblemError: no ``=``, or an empty or malformed key.
    """
    key, sep, text = item.partition("=")
    key = key.strip()
    if not sep or not key or any(not part.strip() for part in key.split(".")):
        raise problem_error(f"--set takes KEY=VALUE with a dotted TOML key (e.g. params.qp.h0=0), "
                            f"got {describe_value(item)}", path)
    try:
        value = tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = text.strip()
    return key, value


def apply_overrides(raw: dict, overrides: Mapping[str, Any] | Sequence[str],
                    path: str | None = None) -> dict:
    """A copy of the parsed file ``raw`` with dotted-key overrides applied.

    Tables along the key are created when missing; a key that crosses a value that is not
    a table is refused. Unknown keys are left to the schema, which names them.

    Raises:
        ProblemError: a malformed ``KEY=VALUE`` or a key through a non-table value.
    """
    items = (overrides.items() if isinstance(overrides, Mapping)
             else [parse_override(o, path) for o in overrides])
    out = copy.deepcopy(raw)
    for key, value in items:
        parts = key.split(".")
        node = out
        for i, part in enumerate(parts[:-1]):
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise problem_error(f"cannot set {key}: {'.'.join(parts[:i + 1])} is not a table", path,
                                    key)
            node = nxt
        node[parts[-1]] = value
    return out


def problem_from_dict(raw: dict, path: str | None = None) -> Problem:
    """Validate a problem given as a dict (the parsed TOML).

    The sections are checked in the order of the package docstring, each by its own
    builder of :mod:`toolkit.problem.sections`; the trocar and the path centre are placed
    from the unperturbed q0.

    Raises:
        ProblemError: one line naming the file, the field and what is allowed.
    """
    pf = parse_problem_file(raw, path)
    check_time(pf.problem, path)
    robot = build_robot(pf.robot, path)
    q_min, q_max, qd_max = build_limits(pf.limits, robot, pf.problem.dt, path)
    q0 = build_start(pf, q_min, q_max, robot.nq, path)
    k0 = Kinematics(robot).evaluate(q0)
    r_rcm = build_trocar(pf.trocar, robot, k0["tip"], k0["shaft_start"], path)
    trajectory = build_trajectory(pf.trajectory, k0["tip"], path, pf.problem.duration)
    qp_params = build_params(pf.params.qp, "vprnn", "params.qp", pf.problem.dt, path)
    rnn_params = build_params(pf.params.rnn, "rnn", "params.rnn", pf.problem.dt, path)
    q0, r_rcm = perturb_start(pf.perturbation, q0, r_rcm, q_min, q_max)
    check_periods(trajectory, pf.problem.dt, path)
    dynamics, compliance = build_dynamics(pf.dynamics, pf.problem.dt, robot, path)

    problem = Problem(
        name=pf.problem.name,
        robot=robot,
        q0=q0,
        r_rcm=r_rcm,
        trajectory=trajectory,
        duration=pf.problem.duration,
        dt=pf.problem.dt,
        alpha=pf.limits.alpha,
        q_min=q_min,
        q_max=q_max,
        qd_max=qd_max,
        qp_params=qp_params,
        rnn_params=rnn_params,
        compliance=compliance,
        dynamics=dynamics,
        rcm_form=RcmForm(pf.method.rcm_form),
        seed=pf.perturbation.seed,
        description=pf.problem.description,
        path=path,
        source=raw,
    )
    check_reachable(problem, path)
    return problem

"""The physical bounds a problem must respect, each with the reason it is where it is.

A value past one of these is refused on load with one line naming the field (exit code 2
from the CLI); none of them is reached by a shipped problem or a study. They are documented
in docs/DESIGN.md §3 (input limits).
"""

from __future__ import annotations

#: Largest number of ticks ``duration / dt`` of a problem (memory: every state is kept).
MAX_TICKS = 10_000_000

#: A surgical instrument (and the flange-to-shaft offset) is at most 1 m long [m].
MAX_TOOL_LENGTH = 1.0

#: The control period lies between 10 us and 0.1 s [s].
MIN_DT, MAX_DT = 1.0e-5, 0.1

#: A path period spans at least 10 control ticks: fewer cannot be tracked by the feedback (20).
MIN_TICKS_PER_PERIOD = 10

#: A joint is commanded at most 50 rad/s [rad/s]: far above any arm's limit, so a typo such
#: as 1e6 (or a velocity_scale that overflows) is refused.
MAX_JOINT_SPEED = 50.0

#: A position limit of ``[limits]`` lies within +-100 rad (16 turns, wider than any
#: joint's range): past it ``alpha (q_lim - q)`` needs no limit at all, and a value such as
#: 1e308 overflows. A joint without limits (continuous) gets none from its robot.
MAX_JOINT_ANGLE = 100.0

#: Largest weight or gain of ``[params.qp]`` / ``[params.rnn]`` (h0 .. h4, k1, k2, beta,
#: lambda) and of ``[dynamics.gains]``. Table I's largest entries are beta = 1e3 and
#: K_X = 3000 N/m, and the studies sweep h0 up to 1e3: this leaves three orders of magnitude.
#: Past it the tick QP cannot be solved to its tolerance: its cost terms scale with the
#: largest weight W, so a double-precision solve resolves its KKT residual only to about
#: 2.2e-16 W, which must stay below the default absolute tolerance 1e-9 (the
#: ``high_accuracy`` profile of :mod:`toolkit.methods.qp.base`): W <= 1e6 gives 2.2e-10.
#: Far past it the solvers lose the tolerance, then iterate without end (docs/DESIGN.md §3
#: gives the measured statuses).
MAX_GAIN = 1.0e6

#: The position-limit gain alpha [1/s] satisfies ``alpha dt <= MAX_ALPHA_DT``: the bound
#: ``q_dot <= alpha (q_max - q)`` integrated over one tick gives
#: ``q+ <= q + alpha dt (q_max - q)``, inside the limit only while alpha dt <= 1.
MAX_ALPHA_DT = 1.0

#: The feedback gains k1, k2 [1/s] of (20) satisfy ``k dt < MAX_FEEDBACK_DT``: a method
#: that realises the commanded task velocity over one tick leaves the error
#: ``e+ = (1 - k dt) e``, which shrinks only while 0 < k dt < 2.
MAX_FEEDBACK_DT = 2.0

#: Largest physical value of ``[dynamics]`` (friction, armature, tool mass, compliance
#: gains, incision stiffness, tip force, sensor noise, mass scale), in SI units: 1e6 lies
#: orders of magnitude past any arm (friction about 1 N m s/rad, a tool under 1 kg, Table
#: I's K_X = 3000 N/m) and keeps every torque the plant computes far from overflow.
MAX_DYNAMICS_VALUE = 1.0e6

#: Longest problem name [characters]; a name is one line (no control characters), since it
#: heads every one-line summary and names default output files.
MAX_NAME_CHARS = 200

#: Largest problem file [bytes]: a problem is a few kB of TOML (a recorded path lives in its
#: own file), so 1 MiB refuses at once what is not a problem (a 20 GB sparse file).
MAX_PROBLEM_FILE_BYTES = 2**20

"""The physical bounds a problem must respect, each with the reason it is where it is.

A value past one of these is refused on load with one line naming the field (exit code 2
from the CLI); none of them is reached by a shipped problem or a study. They are documented
in the README's problem section.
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

"""``python -m toolkit`` runs the rcmkit command line.

SIGINT and SIGTERM that arrive while the command line's modules are still being imported
end the process at once with 130 / 143, like those arriving later (:func:`toolkit.apps.cli.main`).
"""

import signal
import sys


def _terminated(signum: int, frame: object) -> None:
    raise SystemExit(143)


signal.signal(signal.SIGTERM, _terminated)
try:
    from toolkit.apps.cli import main
except KeyboardInterrupt:
    sys.stderr.write("rcmkit: interrupted\n")
    sys.exit(130)

code = main()
# The command is over: a signal during the interpreter's teardown does not change its code.
signal.signal(signal.SIGINT, signal.SIG_IGN)
signal.signal(signal.SIGTERM, signal.SIG_IGN)
sys.exit(code)

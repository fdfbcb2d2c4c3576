"""Suite-wide settings.

Parallel: the README's test command is ``-n auto --dist worksteal`` (pytest-xdist, in the
``test`` extra): one worker per core, an idle worker taking half of a busy one's queue. Every
test takes its own free port (``--port 0``, ``bind(("127.0.0.1", 0))``) and its files under
``tmp_path``, so workers share nothing; the waits of a test that flies a vehicle are hang
guards (minutes), never a speed limit, so a busy neighbour slows a test and does not fail it.
A campaign in lockstep is a ping-pong between two processes that leaves a core idle, so a
second worker finds one to run on (the measured times: README, "Development").

Hypothesis: under CI (the CI environment variable set, as ``.ci/run`` runs) every property test
draws the same examples (``derandomize``) and keeps no example database, so a green CI run is
reproducible; local runs keep exploring new examples and remember the failures they find.
"""

import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("dev", print_blob=True)
settings.load_profile(
    os.environ.get("HYPOTHESIS_PROFILE") or ("ci" if os.environ.get("CI") else "dev")
)

"""Suite-wide settings.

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

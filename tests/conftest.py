"""Suite-wide settings.

Parallel: with pytest-xdist installed (the ``test`` extra) the suite runs on one worker per
core (``-n auto``), tests handed out by work stealing (``--dist worksteal``: the durations range
from milliseconds to a minute, and an idle worker takes half of a busy one's queue). Most of the
suite's time is spent waiting on real-time ``sitl-mock`` flights and ``gcs-ilc`` processes, not
computing. An explicit ``-n``/``--dist`` wins; ``-n 0`` or ``-p no:xdist`` runs it serially.
Every test takes its own free port (``--port 0``, ``bind(("127.0.0.1", 0))``) and files under
``tmp_path``, so workers share nothing.

Hypothesis: under CI (the CI environment variable set, as ``.ci/run`` runs) every property test
draws the same examples (``derandomize``) and keeps no example database, so a green CI run is
reproducible; local runs keep exploring new examples and remember the failures they find.
"""

import os

import pytest
from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("dev", print_blob=True)
settings.load_profile(
    os.environ.get("HYPOTHESIS_PROFILE") or ("ci" if os.environ.get("CI") else "dev")
)


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config):
    """``-n auto --dist worksteal`` unless the command line says otherwise (see above). Here,
    not in ``addopts``: an ``-n`` there is an unknown option under ``-p no:xdist``."""
    if not config.pluginmanager.hasplugin("xdist") or os.environ.get("PYTEST_XDIST_WORKER"):
        return  # serial by choice, or a worker (which must not start workers of its own)
    if config.option.numprocesses is None and not config.option.collectonly:
        config.option.numprocesses = "auto"
    if config.option.numprocesses != 0 and config.option.dist == "no":
        config.option.dist = "worksteal"


def pytest_collection_modifyitems(config, items):
    """Tests marked ``load_sensitive`` fail at random on an overloaded machine (each is a defect
    on record in RELIABILITY.md, with what is known of its cause); a suite that can fail at
    random blocks everything, so they run only when asked: GCS_ILC_LOAD_SENSITIVE=1."""
    if os.environ.get("GCS_ILC_LOAD_SENSITIVE") == "1":
        return
    skip = pytest.mark.skip(
        reason="load-sensitive (RELIABILITY.md); GCS_ILC_LOAD_SENSITIVE=1 runs it"
    )
    for item in items:
        if "load_sensitive" in item.keywords:
            item.add_marker(skip)

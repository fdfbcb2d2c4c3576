"""Where the time to the first trial goes: ``gcs-ilc fly`` with time stamps at its phases.

    cd CHECKOUT && PYTHONPATH=. python /path/to/benchmarks/startup_phases.py \\
        fly missions/default.yaml --trials 1 --out /tmp/run

Runs ``gcs_ilc.cli.main`` with marks on stderr, in seconds since the process started and with
the process's own CPU time: the modules ``fly`` imports first (``gcs_ilc.flight``), the mission
loaded, the wait for the embedded mock's port, the link opened (the design built, the mock
listening), the ``connected:`` and ``start:`` lines, the campaign (the first rest and the
trials), the mock stopped and ``main`` returned. It marks the checkout on
``PYTHONPATH`` (or the installed one), so two checkouts can be compared run by run.
"""

from __future__ import annotations

import os
import resource
import sys
import time


def _since_process_start() -> float:
    ticks = os.sysconf("SC_CLK_TCK")
    with open("/proc/self/stat") as f:
        start = int(f.read().rsplit(")", 1)[1].split()[19]) / ticks
    with open("/proc/uptime") as f:
        return float(f.read().split()[0]) - start


_OFFSET_S = _since_process_start() - time.perf_counter()


def mark(what: str) -> None:
    r = resource.getrusage(resource.RUSAGE_SELF)
    now = time.perf_counter() + _OFFSET_S
    print(f"[{now:6.2f} s, cpu {r.ru_utime + r.ru_stime:5.2f}] {what}", file=sys.stderr, flush=True)


def _wrap(module, name: str) -> None:
    f = getattr(module, name)

    def marked(*a, **k):
        mark("> " + name)
        try:
            return f(*a, **k)
        finally:
            mark("< " + name)

    setattr(module, name, marked)


def main(argv=None) -> int:
    mark("python up")
    import gcs_ilc.cli as cli
    import gcs_ilc.flight  # noqa: F401

    mark("imported gcs_ilc.flight")
    import gcs_ilc.link as link
    import gcs_ilc.mission as mission

    _wrap(mission, "load_mission")
    _wrap(link, "open_link")
    _wrap(cli, "_campaign")
    _wrap(gcs_ilc.flight.EmbeddedSitl, "wait_ready")  # how long gcs-ilc waits for the mock
    _wrap(gcs_ilc.flight.EmbeddedSitl, "stop")
    say = cli.Console.say

    def said(self, text, *a, **k):
        mark("say " + text[:24])
        return say(self, text, *a, **k)

    cli.Console.say = said
    try:
        return cli.main(argv)
    finally:
        mark("main returned")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""Pauses of the ground station at seeded random points: a loaded machine where there is none,
and harder (``benchmarks/lossy_determinism.py --stall``, tests/reliability/test_determinism.py).

The reader thread pauses before 1 % of the messages it parses (up to 50 ms), the flying thread
before 0.5 % of its queue reads (up to 50 ms), and half the trials start up to 1.5 s late
(between the rest and the trial; ``trial_p``, ``trial_s`` choose). In lockstep none of it may
change a sample or a decision.
"""

from __future__ import annotations

import random
import threading
import time

from gcs_ilc.link.pymavlink_link import PymavlinkLink


class Stalls:
    """Pauses of the ground station at points drawn from one seed (``--stall``)."""

    def __init__(self, seed: int, trial_p: float = 0.5, trial_s: tuple = (0.0, 1.5)):
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self.trial_p, self.trial_s = trial_p, trial_s  # the chance and length of a late trial
        self.paused_s = 0.0
        self.reader_pauses = 0  # pauses of the reader thread made (it must pause to be tested)

    def pause(self, p: float, most_s: float, least_s: float = 0.0) -> bool:
        with self._lock:
            hit = self._rng.random() < p
            pause_s = least_s + self._rng.random() * (most_s - least_s)
            if hit:
                self.paused_s += pause_s
        if hit:
            time.sleep(pause_s)
        return hit

    def install(self):
        """Patch the link class; returns a function that takes the patches out again."""
        cls = PymavlinkLink
        names = ("_received", "_received_datagram", "_get", "fly_trial")
        received, datagram = cls._received, cls._received_datagram
        get, fly_trial = cls._get, cls.fly_trial  # _get: static
        own = {name: cls.__dict__[name] for name in names if name in cls.__dict__}

        def _received(link, msg):  # a message parsed alone (pymavlink's recv_match)
            self.reader_pauses += self.pause(0.01, 0.05)
            return received(link, msg)

        def _received_datagram(link, conn, msgs, plain):  # the UDP reader: a datagram's
            for _ in msgs:
                self.reader_pauses += self.pause(0.01, 0.05)
            return datagram(link, conn, msgs, plain)

        def _get(q, timeout_s):
            self.pause(0.005, 0.05)
            return get(q, timeout_s)

        def _fly_trial(link, *a, **k):
            self.pause(self.trial_p, self.trial_s[1], self.trial_s[0])
            return fly_trial(link, *a, **k)

        cls._received, cls._received_datagram = _received, _received_datagram
        cls._get, cls.fly_trial = staticmethod(_get), _fly_trial

        def undo():
            for name in names:
                if name in own:
                    setattr(cls, name, own[name])
                else:
                    delattr(cls, name)

        return undo

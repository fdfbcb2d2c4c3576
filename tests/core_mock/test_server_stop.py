"""A stop that comes before the server's loop starts (a SIGTERM right after the banner, before
``Server.run`` set ``running``) ends the loop at once instead of being lost."""

import threading

from sitl_mock.config import MockConfig
from sitl_mock.server import Server


def test_a_stop_before_run_ends_the_loop():
    server = Server(MockConfig(autopilot="px4", lockstep=True, connect="udpin:127.0.0.1:0"))
    try:
        server.stop()
        loop = threading.Thread(target=server.run, daemon=True)
        loop.start()
        loop.join(30.0)  # the old loop never returned: it set running back to True
        assert not loop.is_alive()
        assert not server.running
    finally:
        server.stop()
        server.transport.close()


def test_a_stop_during_run_still_ends_it():
    server = Server(MockConfig(autopilot="px4", lockstep=True, connect="udpin:127.0.0.1:0"))
    try:
        loop = threading.Thread(target=server.run, daemon=True)
        loop.start()
        server.stop()
        loop.join(30.0)
        assert not loop.is_alive()
    finally:
        server.stop()
        server.transport.close()

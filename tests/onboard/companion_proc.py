"""Start ``gcs-ilc onboard`` as a separate process between a sitl-mock and a test's client."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

READY = re.compile(r"^gcs-ilc onboard: routing \S+ <-> udpin:127\.0\.0\.1:(\d+)\s*$")


class CompanionProcess:
    def __init__(self, autopilot_port: int, *args: str, ready_timeout_s: float = 30.0):
        exe = shutil.which("gcs-ilc", path=str(Path(sys.executable).parent))
        cmd = [exe] if exe else [sys.executable, "-m", "gcs_ilc.cli"]
        cmd += [
            "onboard",
            "--autopilot",
            f"udpout:127.0.0.1:{autopilot_port}",
            "--gcs",
            "udpin:127.0.0.1:0",
            *args,
        ]
        self._stderr = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._stderr, text=True)
        found: list[int] = []

        def read():
            m = READY.match(self.proc.stdout.readline())
            if m:
                found.append(int(m.group(1)))

        t = threading.Thread(target=read, daemon=True)
        t.start()
        t.join(ready_timeout_s)
        if not found:
            self.stop()
            raise RuntimeError(f"gcs-ilc onboard did not start: {self.stderr_text()}")
        self.port = found[0]

    def stderr_text(self) -> str:
        self._stderr.seek(0)
        return self._stderr.read()

    def stop(self) -> int | None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return self.proc.returncode

    def cleanup(self) -> None:
        self.stop()
        self._stderr.close()

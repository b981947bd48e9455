"""A signalled daemon ends within its grace even when its main thread is stuck (a hung Zenoh put or close)."""

import signal
import subprocess
import sys
import time

STUCK = """
import threading, sys
from common.runtime import StopFlag, setup_logging
setup_logging()
stop = StopFlag(exit_grace_s=0.5)
print("ready", flush=True)
held = threading.Lock(); held.acquire()
held.acquire()  # stuck for ever, as in a native call that never returns
"""

CLEAN = """
import sys, time
from common.runtime import StopFlag, exit_now
stop = StopFlag(exit_grace_s=5.0)
print("ready", flush=True)
while not stop.wait(0.01):
    pass
exit_now(0 if stop.signal == "SIGTERM" else 7)
"""


def _start(code: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    return p


def test_a_stuck_process_exits_after_the_grace():
    p = _start(STUCK)
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=10) == 0
    assert 0.4 < time.monotonic() - t0 < 8
    assert "exit_forced" in p.stderr.read()


def test_a_responsive_process_stops_on_its_own_before_the_grace():
    p = _start(CLEAN)
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=10) == 0  # 0 only if the flag saw SIGTERM
    assert time.monotonic() - t0 < 4
    assert "exit_forced" not in p.stderr.read()

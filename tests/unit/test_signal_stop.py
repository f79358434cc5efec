"""A stop signal never hangs a process (``clock.SignalStop``): a handler runs between two bytecodes of
the main thread, which may then hold the lock of the stop Event's Condition (Event.wait takes it again
when a timed wait ends); a handler that calls Event.set itself waits for that lock for ever (found:
``needlerig rig`` stuck after SIGTERM, its daemon and emulator left running)."""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

#: the signal arrives while the main thread holds the Condition's lock, then the process waits for
#: the stop and exits 0 (``{handler}``: how the handler is installed)
SCRIPT = """
import os, signal, sys, threading
sys.path.insert(0, {root!r})
from needlerig.clock import SignalStop
stop = threading.Event()
{handler}
with stop._cond:  # as Event.wait holds it between its timed wait and its return
    os.kill(os.getpid(), signal.SIGTERM)
    sum(range(1000))  # bytecodes: the handler runs here, the lock held
print("set" if stop.wait(5.0) else "not set", flush=True)
"""


def run(handler: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", SCRIPT.format(root=str(ROOT), handler=handler)],
                          capture_output=True, text=True, timeout=20)


def test_a_signal_while_the_event_lock_is_held_stops_the_process():
    done = run("signals = SignalStop(stop).install()")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "set"


def test_a_handler_that_sets_the_event_itself_hangs_there():
    """What the test above guards against (so it can fail): the plain handler never returns."""
    with pytest.raises(subprocess.TimeoutExpired):
        subprocess.run([sys.executable, "-c", SCRIPT.format(
            root=str(ROOT), handler="signal.signal(signal.SIGTERM, lambda *_: stop.set())")],
            capture_output=True, text=True, timeout=5)


def test_the_previous_handlers_come_back_and_the_signal_is_recorded():
    import signal
    import threading

    from needlerig.clock import SignalStop

    before = signal.getsignal(signal.SIGUSR1)
    stop = threading.Event()
    with SignalStop(stop, (signal.SIGUSR1,)) as signals:
        assert signal.getsignal(signal.SIGUSR1) != before
        signal.raise_signal(signal.SIGUSR1)
        assert stop.wait(5.0)
        assert signals.caught == [signal.SIGUSR1]
    assert signal.getsignal(signal.SIGUSR1) == before

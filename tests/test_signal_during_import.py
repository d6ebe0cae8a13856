"""A signal that arrives while a module is being imported is handled once the import is
done (:func:`somlab.stop.after_imports`). Raised inside ``import torch``, the handler's
KeyboardInterrupt crossed torch's C++ frames and aborted the process (SIGABRT, "terminate
called after throwing 'pybind11::error_already_set'": CI of stop 35, the dry run stopped
while its probe imported torch). A child process imports a slow pure-Python module and is
signalled half-way through it."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

CHILD = """
import os, signal, sys, threading, time
from somlab.stop import after_imports

def handle(signum, frame):
    raise KeyboardInterrupt

if sys.argv[1] == "deferred":
    handle = after_imports(handle)
signal.signal(signal.SIGTERM, handle)
sys.path.insert(0, sys.argv[2])
threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGTERM)).start()
try:
    import slow_module
    time.sleep(5)
    print("not interrupted")
except KeyboardInterrupt:
    done = getattr(sys.modules.get("slow_module"), "DONE", False)
    print("interrupted;", "whole" if done else "half")
"""

SLOW_MODULE = """
import time
_start = time.monotonic()
while time.monotonic() - _start < 1.5:  # bytecode the whole time: a signal can land here
    pass
DONE = True
"""


def _run(mode: str, tmp_path: Path, child: str = CHILD) -> str:
    (tmp_path / "slow_module.py").write_text(SLOW_MODULE)
    out = subprocess.run(
        [sys.executable, "-c", child, mode, str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    return out.stdout.strip()


def test_a_plain_handler_breaks_the_import_half_way(tmp_path: Path) -> None:
    """The hazard itself: without the deferral the interrupt lands inside the import."""
    assert _run("plain", tmp_path) == "interrupted; half"


def test_a_deferred_handler_runs_once_the_import_is_done(tmp_path: Path) -> None:
    assert _run("deferred", tmp_path) == "interrupted; whole"


@pytest.mark.parametrize("mode", ["plain", "deferred"])
def test_outside_an_import_the_handler_runs_at_once(mode: str, tmp_path: Path) -> None:
    """Not importing, the deferred handler is the handler: the signal interrupts the sleep
    at once, well before the 5 s sleep ends."""
    start = time.monotonic()
    out = _run(mode, tmp_path, CHILD.replace("import slow_module", "pass"))
    assert out.startswith("interrupted;")
    assert time.monotonic() - start < 4

"""A multi-process join that cannot complete ends in one line, on time, and Ctrl-C ends it.

The report: ``train --coordinator-address 127.0.0.1:12399 --num-processes 2
--process-id 1`` with nothing listening ignored SIGINT, ran about 307 s and
aborted with a C++ stack; port 99999 was not refused. Each command runs in a
child process that imports the command line first, says so, and starts the
command when told: the times are those of the command, not of Python's imports.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ssd_jax import __main__ as cli
from ssd_jax.data import save
from tests.helpers import make_dataset
from tests.helpers_files import digests

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 5
ALLOWANCE_S = 10  # the join must fail within the timeout plus this
CHILD = """
import signal, sys
signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal, whatever the test runner's is
from ssd_jax import __main__ as cli
print("ready", flush=True)
sys.stdin.readline()
cli.main(sys.argv[1:])
"""


def free_port() -> int:
    """A port nothing listens on now."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def join_command(data: Path, out: Path, port: int, timeout: int | None = TIMEOUT_S) -> list[str]:
    """The report's command: process 1 of 2, with the coordinator on 127.0.0.1:``port``."""
    command = ["train", "--data", str(data), "--out", str(out), "--preset", "smoke", "--coordinator-address",
               f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", "1"]
    return command + ([] if timeout is None else ["--initialization-timeout", str(timeout)])


def started(argv: list[str]) -> subprocess.Popen:
    """The child process of ``CHILD`` with ``argv``, its imports done, not yet told to start."""
    child = subprocess.Popen([sys.executable, "-c", CHILD, *argv], cwd=REPO, stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert child.stdout.readline().strip() == "ready"
    return child


@pytest.fixture
def data(tmp_path) -> Path:
    return save(make_dataset(num_objects=2, num_deformations=3), tmp_path / "spheres.npz")


def test_case5_a_join_with_no_coordinator_fails_within_the_timeout_in_one_line(data, tmp_path):
    port = free_port()
    child = started(join_command(data, tmp_path / "r", port))
    go = time.perf_counter()
    _, err = child.communicate("\n", timeout=TIMEOUT_S + 60)
    seconds = time.perf_counter() - go
    assert child.returncode == 1
    assert err.splitlines() == [f"error: process 1 could not join the job at 127.0.0.1:{port} within "
                                f"--initialization-timeout {TIMEOUT_S} s: is process 0 running there, with the same "
                                "--num-processes, and is the port reachable?"]
    assert TIMEOUT_S <= seconds < TIMEOUT_S + ALLOWANCE_S
    assert not (tmp_path / "r").exists()


def test_case5_ctrl_c_ends_a_join_at_once_in_one_line(data, tmp_path):
    with socket.socket() as listener:  # stands where a coordinator would, so the join is seen to start
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        listener.settimeout(60)
        port = listener.getsockname()[1]
        child = started(join_command(data, tmp_path / "r", port, timeout=None))  # the default: 60 s
        child.stdin.write("\n")
        child.stdin.flush()
        connection, _ = listener.accept()  # the join is under way
        interrupted = time.perf_counter()
        child.send_signal(signal.SIGINT)
        _, err = child.communicate(timeout=60)
        seconds = time.perf_counter() - interrupted
        connection.close()
    assert child.returncode == 130
    assert err.splitlines() == [f"error: interrupted while joining the job at 127.0.0.1:{port}"]
    assert seconds < 5
    assert not (tmp_path / "r").exists()


def test_case5_a_port_out_of_range_is_refused_before_any_join(data, tmp_path):
    before = digests(tmp_path)
    with pytest.raises(SystemExit) as stop:
        cli.main(join_command(data, tmp_path / "r", 99999))
    assert stop.value.code == ("error: --coordinator-address (or $JAX_COORDINATOR_ADDRESS) '127.0.0.1:99999': "
                               "expected HOST:PORT with a port from 1 to 65535 (python -m ssd_jax --debug train ... "
                               "shows the traceback)")
    assert digests(tmp_path) == before

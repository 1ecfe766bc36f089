"""Multi-process (multi-host) training: one JAX process per host, joined by ``jax.distributed``.

    settings = cluster_settings(coordinator, num_processes, process_id)   # flags, else environment
    initialize(settings)     # before any JAX computation; nothing for a single process

Each process runs the same command; together they form one job whose devices
make one data-parallel mesh (``ssd_jax.training.data_parallel_mesh``). The
usual settings, as flags or environment variables (a flag wins):

    --coordinator-address HOST:PORT   JAX_COORDINATOR_ADDRESS   process 0's host and a free port (1-65535)
    --num-processes N                 JAX_NUM_PROCESSES         processes in the job
    --process-id I                    JAX_PROCESS_ID            this process, 0 <= I < N

or ``--cluster-auto`` (``SSD_JAX_CLUSTER_AUTO=1``): JAX reads them from the
cluster's scheduler (Slurm, Open MPI, Kubernetes, Cloud TPU). On CPUs the
processes' collectives run over gloo (``jax_cpu_collectives_implementation``).
How to launch a job: docs/multihost.md.

A join that has not completed after ``--initialization-timeout`` seconds
(default 60), or that Ctrl-C interrupts, ends the process at once with one
line, ``error: ...``: the join runs in a thread while the main thread waits
(so SIGINT is honoured), and JAX cannot take back a join in progress, which
its own deadline (``JOIN_GRACE_SECONDS`` later) would end in an abort.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import threading
import time
from typing import Mapping, NoReturn

import jax

from ssd_jax.console import bounded_int

ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"
ENV_CLUSTER_AUTO = "SSD_JAX_CLUSTER_AUTO"
CPU_COLLECTIVES = "gloo"
DEFAULT_INITIALIZATION_TIMEOUT = 60  # seconds a process waits for the whole job to join
MAX_INITIALIZATION_TIMEOUT = 24 * 3600
JOIN_GRACE_SECONDS = 5  # JAX's own deadline comes this much after ours, so that ours ends a failed join
WAIT_SLICE_SECONDS = 0.1  # the main thread wakes this often while the join runs
MAX_PORT = 65_535
INTERRUPTED = 130  # the exit status of a join Ctrl-C ends (128 + SIGINT)


class ClusterSettingsError(ValueError):
    """Settings of a multi-process job that cannot start one; the message names the flag and variable."""


@dataclasses.dataclass(frozen=True)
class ClusterSettings:
    """How this process joins a job: the coordinator, the job's size and this process's id (all
    None: a single process), or ``auto``: JAX detects them from the cluster's scheduler."""

    coordinator_address: str | None = None
    num_processes: int | None = None
    process_id: int | None = None
    auto: bool = False
    initialization_timeout: int = DEFAULT_INITIALIZATION_TIMEOUT  # seconds

    @property
    def is_distributed(self) -> bool:
        """Whether this process is one of several."""
        return self.auto or self.num_processes is not None


def _integer(value: str | int | None, flag: str, variable: str) -> int | None:
    """``value`` (a flag's or an environment variable's) as an int; None stays None."""
    if value is None or isinstance(value, int):
        return value
    try:
        return int(value)
    except ValueError:
        raise ClusterSettingsError(f"{flag} (or ${variable}): expected an integer, got {value!r}") from None


def check_address(coordinator: str) -> str:
    """``coordinator`` itself if it is HOST:PORT with a port from 1 to 65535 (an IPv6 host in
    brackets, ``[::1]:1234``); ``ClusterSettingsError`` naming the flag and variable otherwise."""
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit() or not 1 <= int(port) <= MAX_PORT:
        raise ClusterSettingsError(f"--coordinator-address (or ${ENV_COORDINATOR}) {coordinator!r}: expected "
                                   f"HOST:PORT with a port from 1 to {MAX_PORT}")
    return coordinator


def cluster_settings(coordinator_address: str | None = None, num_processes: int | str | None = None,
                     process_id: int | str | None = None, auto: bool = False,
                     environ: Mapping[str, str] = os.environ,
                     initialization_timeout: int = DEFAULT_INITIALIZATION_TIMEOUT) -> ClusterSettings:
    """The settings from the flags, each missing one from its environment variable; refuses an
    incomplete or inconsistent set or a malformed address, naming the flag and variable."""
    coordinator = coordinator_address or environ.get(ENV_COORDINATOR) or None
    if coordinator is not None:
        check_address(coordinator)
    count = _integer(num_processes if num_processes is not None else environ.get(ENV_NUM_PROCESSES),
                     "--num-processes", ENV_NUM_PROCESSES)
    index = _integer(process_id if process_id is not None else environ.get(ENV_PROCESS_ID),
                     "--process-id", ENV_PROCESS_ID)
    auto = auto or environ.get(ENV_CLUSTER_AUTO, "") not in ("", "0")
    if auto:
        return ClusterSettings(coordinator, count, index, True, initialization_timeout)
    given = {"--coordinator-address": coordinator, "--num-processes": count, "--process-id": index}
    if all(value is None for value in given.values()):
        return ClusterSettings()
    missing = [flag for flag, value in given.items() if value is None]
    if missing:
        variables = {"--coordinator-address": ENV_COORDINATOR, "--num-processes": ENV_NUM_PROCESSES,
                     "--process-id": ENV_PROCESS_ID}
        raise ClusterSettingsError(
            "a multi-process job needs all three of --coordinator-address, --num-processes and --process-id; "
            f"missing {', '.join(f'{flag} (or ${variables[flag]})' for flag in missing)}"
        )
    if count < 1 or not 0 <= index < count:
        raise ClusterSettingsError(f"--process-id {index} with --num-processes {count}: need 0 <= id < count")
    return ClusterSettings(coordinator, count, index, False, initialization_timeout)


def add_options(parser: argparse.ArgumentParser) -> None:
    """Adds the module docstring's flags to ``parser``."""
    group = parser.add_argument_group("multi-process job (docs/multihost.md)")
    group.add_argument("--coordinator-address", metavar="HOST:PORT",
                       help=f"process 0's address (default: ${ENV_COORDINATOR})")
    group.add_argument("--num-processes", type=int, metavar="N",
                       help=f"processes in the job (default: ${ENV_NUM_PROCESSES}; none: one process)")
    group.add_argument("--process-id", type=int, metavar="I", help=f"this process, 0..N-1 (default: ${ENV_PROCESS_ID})")
    group.add_argument("--cluster-auto", action="store_true",
                       help=f"let JAX read the job from Slurm, Open MPI, Kubernetes or Cloud TPU "
                            f"(or ${ENV_CLUSTER_AUTO}=1)")
    group.add_argument("--initialization-timeout", type=bounded_int(1, MAX_INITIALIZATION_TIMEOUT),
                       default=DEFAULT_INITIALIZATION_TIMEOUT, metavar="S",
                       help="seconds to wait for every process to join (default: %(default)s)")


def settings_from_args(args: argparse.Namespace) -> ClusterSettings:
    """The settings of parsed ``add_options`` flags, the environment filling the gaps."""
    return cluster_settings(args.coordinator_address, args.num_processes, args.process_id, args.cluster_auto,
                            initialization_timeout=args.initialization_timeout)


def _end_at_once(message: str, status: int) -> NoReturn:
    """Ends the process with ``error: message`` on stderr, skipping the exit handlers (JAX's would wait
    for the join in progress)."""
    sys.stdout.flush()
    print(f"error: {message}", file=sys.stderr, flush=True)
    os._exit(status)


def _join(settings: ClusterSettings, outcome: dict) -> None:
    """``jax.distributed.initialize`` of ``settings``; an exception it raises is left in ``outcome``."""
    try:
        jax.distributed.initialize(coordinator_address=settings.coordinator_address,  # None: the scheduler's
                                   num_processes=settings.num_processes, process_id=settings.process_id,
                                   initialization_timeout=settings.initialization_timeout + JOIN_GRACE_SECONDS)
    except Exception as error:  # re-raised in the caller's thread
        outcome["error"] = error


def initialize(settings: ClusterSettings) -> None:
    """Joins the job ``settings`` describe (``jax.distributed.initialize``), with gloo for CPU
    collectives; nothing for a single process. Call it before any JAX computation. A join that
    does not complete within the timeout, or is interrupted, ends the process (the module docstring)."""
    if not settings.is_distributed:
        return
    jax.config.update("jax_cpu_collectives_implementation", CPU_COLLECTIVES)
    where = settings.coordinator_address or "the scheduler's coordinator"
    outcome: dict = {}
    thread = threading.Thread(target=_join, args=(settings, outcome), name="join the job", daemon=True)
    deadline = time.monotonic() + settings.initialization_timeout
    try:
        thread.start()
        while thread.is_alive() and time.monotonic() < deadline:
            # short waits: the kernel may deliver SIGINT to the joining thread, and the main thread
            # runs Python's handler only when it wakes
            thread.join(min(WAIT_SLICE_SECONDS, max(0.0, deadline - time.monotonic())))
    except KeyboardInterrupt:
        _end_at_once(f"interrupted while joining the job at {where}", INTERRUPTED)
    if thread.is_alive():
        who = "this process" if settings.process_id is None else f"process {settings.process_id}"  # None: auto
        _end_at_once(f"{who} could not join the job at {where} within "
                     f"--initialization-timeout {settings.initialization_timeout} s: is process 0 running there, "
                     "with the same --num-processes, and is the port reachable?", 1)
    if "error" in outcome:
        raise outcome["error"]

"""Multi-process (multi-host) training: one JAX process per host, joined by ``jax.distributed``.

    settings = cluster_settings(coordinator, num_processes, process_id)   # flags, else environment
    initialize(settings)     # before any JAX computation; nothing for a single process

Each process runs the same command; together they form one job whose devices
make one data-parallel mesh (``ssd_jax.training.data_parallel_mesh``). The
usual settings, as flags or environment variables (a flag wins):

    --coordinator-address HOST:PORT   JAX_COORDINATOR_ADDRESS   process 0's host and a free port
    --num-processes N                 JAX_NUM_PROCESSES         processes in the job
    --process-id I                    JAX_PROCESS_ID            this process, 0 <= I < N

or ``--cluster-auto`` (``SSD_JAX_CLUSTER_AUTO=1``): JAX reads them from the
cluster's scheduler (Slurm, Open MPI, Kubernetes, Cloud TPU). On CPUs the
processes' collectives run over gloo (``jax_cpu_collectives_implementation``).
How to launch a job: docs/multihost.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from typing import Mapping

import jax

ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"
ENV_CLUSTER_AUTO = "SSD_JAX_CLUSTER_AUTO"
CPU_COLLECTIVES = "gloo"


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


def cluster_settings(coordinator_address: str | None = None, num_processes: int | str | None = None,
                     process_id: int | str | None = None, auto: bool = False,
                     environ: Mapping[str, str] = os.environ) -> ClusterSettings:
    """The settings from the flags, each missing one from its environment variable; refuses an
    incomplete or inconsistent set, naming the flag and variable."""
    coordinator = coordinator_address or environ.get(ENV_COORDINATOR) or None
    count = _integer(num_processes if num_processes is not None else environ.get(ENV_NUM_PROCESSES),
                     "--num-processes", ENV_NUM_PROCESSES)
    index = _integer(process_id if process_id is not None else environ.get(ENV_PROCESS_ID),
                     "--process-id", ENV_PROCESS_ID)
    auto = auto or environ.get(ENV_CLUSTER_AUTO, "") not in ("", "0")
    if auto:
        return ClusterSettings(coordinator, count, index, auto=True)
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
    if ":" not in coordinator:
        raise ClusterSettingsError(f"--coordinator-address {coordinator!r}: expected HOST:PORT")
    return ClusterSettings(coordinator, count, index)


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


def settings_from_args(args: argparse.Namespace) -> ClusterSettings:
    """The settings of parsed ``add_options`` flags, the environment filling the gaps."""
    return cluster_settings(args.coordinator_address, args.num_processes, args.process_id, args.cluster_auto)


def initialize(settings: ClusterSettings) -> None:
    """Joins the job ``settings`` describe (``jax.distributed.initialize``), with gloo for CPU
    collectives; nothing for a single process. Call it before any JAX computation."""
    if not settings.is_distributed:
        return
    jax.config.update("jax_cpu_collectives_implementation", CPU_COLLECTIVES)
    jax.distributed.initialize(coordinator_address=settings.coordinator_address,  # None: the scheduler's
                               num_processes=settings.num_processes, process_id=settings.process_id)

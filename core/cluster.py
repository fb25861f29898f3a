"""Starting or joining the Ray cluster that sweeps and sharded data generation run on.

:func:`start_ray` is the one place that calls ``ray.init``: no dashboard, no usage statistics,
worker logs not forwarded to the driver, and workers that run single-threaded numerics
(``OMP_NUM_THREADS`` = ``MKL_NUM_THREADS`` = 1), headless MuJoCo (``MUJOCO_GL``) and import
this source tree (its root on ``PYTHONPATH``). Ray is imported only when it is called.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from pathlib import Path

__all__ = ["PROJECT_ROOT", "start_ray", "worker_env"]

PROJECT_ROOT = Path(__file__).resolve().parents[1]
"""The folder that holds ``core/`` and the other packages."""


def worker_env(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment variables of the Ray workers (``extra`` on top)."""
    path = os.pathsep.join(p for p in (str(PROJECT_ROOT), os.environ.get("PYTHONPATH")) if p)
    env = {
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "RAY_USAGE_STATS_ENABLED": "0",
        "RERUN_DISABLE_ANALYTICS": "1",
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        "PYTHONPATH": path,
    }
    return env | dict(extra or {})


def start_ray(
    workers: int, address: str | None = None, *, env_vars: Mapping[str, str] | None = None
) -> bool:
    """Starts a local Ray cluster or joins one, unless Ray is initialised already.

    Args:
        workers: CPUs of the local cluster started here (ignored with ``address``).
        address: join this running cluster (``ray start --head``) instead.
        env_vars: more environment variables for the workers (over :func:`worker_env`).

    Returns:
        Whether this call started (or joined) Ray, i.e. whether the caller should shut it
        down; False when Ray was initialised before, which is then used and left running.

    Raises:
        ConnectionError: the cluster at ``address`` cannot be joined.
    """
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    if ray.is_initialized():
        return False
    kwargs = {"address": address} if address else {"num_cpus": workers}
    ray.init(
        include_dashboard=False,
        log_to_driver=False,
        logging_level=logging.WARNING,
        runtime_env={"env_vars": worker_env(env_vars)},
        **kwargs,
    )
    return True

"""Planning task definitions: what a task *is*, not how an experiment runs.

A :class:`~tasks.base.Task` holds a task's env factory, its cost on predicted observations,
its success test (on predictions and on the true simulator state), horizon, episode length,
observation parts and drawing hints. Modules:

    :mod:`tasks.base`      the :class:`~tasks.base.Task` dataclass and the registry.
    :mod:`tasks.rrc`       Robot Remote Control (supplement B.3).
    :mod:`tasks.shepherd`  Shepherd (supplement B.4).
    :mod:`tasks.fetch`     Fetch Pick&Place (supplement B.5).

The jobs that use tasks - planning episodes, tables, recordings, diagnosis, sweeps - live in
:mod:`jobs`, downstream of this package (docs/architecture.md): nothing here imports ``jobs``.

>>> from tasks import get_task
>>> get_task("shepherd").horizon
100
"""

from tasks import fetch, rrc, shepherd  # noqa: F401  (register the tasks)
from tasks.base import Task, get_task, register_task, task_names

__all__ = ["Task", "get_task", "register_task", "task_names"]

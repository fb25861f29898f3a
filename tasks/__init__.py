"""Planning tasks: env factory, cost on predicted observations, success, horizon, episode length.

>>> from tasks import get_task
>>> get_task("shepherd").horizon
100
"""

from tasks import fetch, rrc, shepherd  # noqa: F401  (register the tasks)
from tasks.base import Task, get_task, register_task, task_names

__all__ = ["Task", "get_task", "register_task", "task_names"]

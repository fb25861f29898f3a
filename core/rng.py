"""Running code without disturbing the global random generators.

Evaluations inside a training run (checkpoint selection by planning, zero-shot RL evaluations)
may draw from the global torch, numpy and ``random`` generators; :func:`isolated_rng` puts all
three back afterwards, so the training draws what it would have drawn without them.
"""

from __future__ import annotations

import contextlib
import random
from collections.abc import Iterator


@contextlib.contextmanager
def isolated_rng() -> Iterator[None]:
    """Restores the global torch, numpy and ``random`` generators' states on leaving."""
    import numpy as np
    import torch

    states = torch.get_rng_state(), np.random.get_state(), random.getstate()
    try:
        yield
    finally:
        torch.set_rng_state(states[0])
        np.random.set_state(states[1])
        random.setstate(states[2])

import os

import pytest

from environments.datasets import GenerateConfig, generate_dataset

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")


@pytest.fixture(scope="session")
def rrc_data(tmp_path_factory):
    """Tiny RRC D_time and D_random datasets (64/32/32 sequences)."""
    root = tmp_path_factory.mktemp("rrc-data")
    time = generate_dataset(
        GenerateConfig(task="rrc", policy="time", sizes=(64, 32, 32), seed=0), root / "time"
    )
    rand = generate_dataset(
        GenerateConfig(task="rrc", policy="random", sizes=(64, 32, 32), seed=1), root / "random"
    )
    return {"time": time, "random": rand}

"""Our PPO against torch-ac 1.4.0's PPOAlgo (benchmarks/bench_rl_torch_ac.py --crosscheck).

From the same weights, generator state and environment seeds both collect the same rollout and
make the same update, up to float rounding; the one intended difference is the bootstrap of
time-limit truncations. Runs in a subprocess: importing torch-ac sets the multiprocessing start
method, and its environments live in forked workers.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch_ac")

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = """
import dataclasses, importlib.util, json, sys
spec = importlib.util.spec_from_file_location("bench", "benchmarks/bench_rl_torch_ac.py")
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)
from rl.ppo import PPOConfig
cfg = PPOConfig(cell=sys.argv[1], num_envs=4, steps_per_env=32, recurrence=8, batch_size=32,
                max_steps=12, bootstrap_truncation=sys.argv[2] == "1")
if cfg.cell == "gatelord":
    cfg = dataclasses.replace(cfg, gate_penalty=0.0, gate_noise_std=0.0)
with bench.reaped_children():
    print(json.dumps(bench.crosscheck(cfg, int(sys.argv[3]))))
"""


def _crosscheck(cell: str, bootstrap: bool, updates: int) -> list[dict]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    args = [cell, "1" if bootstrap else "0", str(updates)]
    done = subprocess.run([sys.executable, "-c", SCRIPT, *args],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("cell", ["lstm", pytest.param("gatelord", marks=pytest.mark.slow)])
def test_our_update_is_torch_acs(cell):
    for report in _crosscheck(cell, bootstrap=False, updates=2):
        assert report["episodes ended in the rollout"] > 0  # max_steps=12: truncations
        assert report["parameter change (ours)"] > 1e-4
        for key, value in report.items():
            if key.startswith("rollout"):
                assert value <= 1e-6, key  # log_prob: rounding of a second normalisation
        assert report["grad norm per batch"] <= 1e-6
        for key in ("policy_loss", "value_loss", "entropy"):
            assert report[f"{key}, last epoch's mean"] <= 1e-6, key
        assert report["parameters after the update"] <= 1e-6


@pytest.mark.slow
def test_the_truncation_bootstrap_is_the_one_difference():
    report = _crosscheck("lstm", bootstrap=True, updates=1)[0]
    assert report["rollout action"] == 0 and report["rollout value"] == 0
    assert report["rollout reward"] > 1e-4  # gamma V(final observation) added
    assert report["rollout advantage"] > 1e-4

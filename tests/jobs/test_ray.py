"""The Ray backend: 2 local workers, a worker killed mid-cell and retried, joining a cluster,
Ctrl-C and SIGTERM. Each test starts its own small Ray (10-25 s here): the retry test runs by
default, the others are marked slow (`pytest -m slow tests/jobs`)."""

import _thread
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from jobs.cell import cell_status, read_record, run_cell
from jobs.sweep import run_sweep
from tests.jobs.helpers import crash_once, make_cells, sleep_forever

ray = pytest.importorskip("ray")


def test_two_workers_retry_a_killed_worker_and_rerun_skips(tmp_path, rrc_data):
    cells = make_cells(rrc_data, models=("gatelord", "gru"), seeds=(0, 1), epochs=2,
                       eval_every=1)  # fmt: skip
    out = tmp_path / "sweep"
    result = run_sweep(cells, out, backend="ray", workers=2, runner=crash_once, retries=2,
                       show_progress=False)  # fmt: skip
    assert not ray.is_initialized()  # the Ray started here is shut down
    assert result.failed == [] and len(result.done) == 4, result
    crashed = {c.name for c in cells if c.seed == 1}
    assert {p.name.removeprefix("crashed-") for p in out.glob("crashed-*")} == crashed
    for outcome in result.done:
        record = read_record(out / outcome["name"])
        if outcome["name"] in crashed:  # killed after epoch 1, retried, resumed from epoch 1
            assert outcome["attempt"] == 2 and record["stages"]["train"]["resumed"] is True
            log = (out / "logs" / f"{outcome['name']}.log").read_text()
            assert "attempt 1" in log and "attempt 2" in log
        else:
            assert outcome["attempt"] == 1 and record["stages"]["train"]["resumed"] is False
        assert record["stages"]["train"]["epochs"] == 2
    assert all(cell_status(c, out) == "done" for c in cells)
    # the killed-and-resumed cell ends as an uninterrupted local run does
    resumed = next(c for c in cells if c.name in crashed)
    local = tmp_path / "local"
    assert run_cell(resumed, local)["status"] == "done"
    assert (
        read_record(out / resumed.name)["summary"] == read_record(local / resumed.name)["summary"]
    )
    again = run_sweep(cells, out, backend="ray", workers=2, show_progress=False)
    assert sorted(again.skipped) == sorted(c.name for c in cells) and not again.done
    assert not ray.is_initialized()  # nothing to run: no Ray started


@pytest.mark.slow
def test_join_a_running_cluster_with_address(tmp_path, rrc_data):
    head = subprocess.Popen(
        [sys.executable, "-c",
         "import ray, sys; ray.init(num_cpus=2, include_dashboard=False); "
         "print(ray.get_runtime_context().gcs_address, flush=True); sys.stdin.read(); "
         "ray.shutdown()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    try:
        address = head.stdout.readline().strip()
        assert address, "the head did not start"
        cells = make_cells(rrc_data, models=("gru",), seeds=(0, 1))
        result = run_sweep(cells, tmp_path, backend="ray", address=address, show_progress=False)
        assert len(result.done) == 2 and not result.failed, result
        assert not ray.is_initialized()
    finally:
        head.stdin.close()
        head.wait(timeout=60)


@pytest.mark.slow
@pytest.mark.parametrize("stop", ["Ctrl-C", "SIGTERM"])
def test_ctrl_c_or_sigterm_cancels_the_tasks_and_shuts_ray_down(tmp_path, rrc_data, stop):
    cells = make_cells(rrc_data, models=("gru",), seeds=(0,))
    pid_file = tmp_path / f"pid-{cells[0].name}"

    def interrupt_when_running():
        deadline = time.time() + 120
        while not pid_file.exists() and time.time() < deadline:
            time.sleep(0.2)
        if stop == "SIGTERM":  # after ray.init, which installs a handler of its own
            os.kill(os.getpid(), signal.SIGTERM)
        else:
            _thread.interrupt_main()

    threading.Thread(target=interrupt_when_running, daemon=True).start()
    result = run_sweep(cells, tmp_path, backend="ray", workers=1, runner=sleep_forever,
                       show_progress=False)  # fmt: skip
    assert result.interrupted and result.stopped_by == stop and not result.done
    assert not ray.is_initialized()
    pid = int(pid_file.read_text())
    for _ in range(50):  # the worker is killed
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.2)
    else:
        pytest.fail(f"worker {pid} still alive after Ctrl-C")

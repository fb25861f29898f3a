"""Rerun recording of a world model's predictions against the real sequences.

``gatelord evaluate --rerun OUT.rrd`` (Billiard Ball, like supplement Fig. 16a).

Per sequence ``s`` the recording holds, under ``sequence_{s:04d}/``:

* ``table`` - the observation box [-1, 1]^2 (the Billiard cloth) as a static outline;
* ``real/ball``, ``real/path`` - the real position o_t and its trail up to t;
* ``predicted/ball``, ``predicted/path`` - the model's autoregressive prediction of o_t (the
  first k positions are the real inputs it is given) and its trail;
* ``gate_open`` - a ring at the input position of every step at which a gate opened
  (GateL0RD), kept for the rest of the sequence;
* ``error`` - |o_hat_t - o_t| as a time series, ``gates_open`` - the number of gates open at
  input t, ``latent/h{i}`` - h_t - h_0 per dimension (the autoregressive run's latents, h_t at
  step t), ``event/{name}`` - the dataset's flags
  (e.g. the Billiard ``collision`` and ``pocketed``) as 0/1.

Time line: ``step`` (t within the sequence). Observations of size 2 only.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from world_models.data import SequenceData
from world_models.evaluate import autoregressive_inputs, predict, relative_latents

_REAL, _PRED, _GIVEN, _RING = (200, 200, 200), (230, 60, 50), (60, 110, 230), (20, 20, 20)


def record_predictions(model: torch.nn.Module, data: SequenceData, indices: list[int],
                       path: str | Path, application_id: str = "gatelord") -> Path:
    """Write the predictions of ``model`` on the sequences ``indices`` of ``data`` to ``path``.

    Raises:
        ValueError: for observations not of size 2 or no sequences.
    """
    if data.obs.shape[-1] != 2 or not indices:
        raise ValueError(f"record_predictions: needs 2D observations and sequences, got obs "
                         f"size {data.obs.shape[-1]}, {len(indices)} sequences")
    os.environ.setdefault("RERUN_DISABLE_ANALYTICS", "1")
    import rerun as rr

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    subset = data.subset(indices)
    auto = predict(model, subset, teacher_prob=0.0)
    k = model.config.init_steps
    inputs = autoregressive_inputs(subset.obs, auto.pred_obs, k)  # [S, T, 2]
    latents = None if auto.latent is None else relative_latents(auto)
    rec = rr.RecordingStream(application_id)
    rec.save(str(path))
    try:
        for row, seq in enumerate(indices):
            _log_sequence(rr, rec, f"sequence_{seq:04d}", subset, auto, inputs, latents, row, k)
    finally:
        rec.flush()
        rec.disconnect()
    return path


def _log_sequence(rr: Any, rec: Any, root: str, data: SequenceData, auto: Any,
                  all_inputs: torch.Tensor, latents: tuple | None, row: int, k: int) -> None:
    real = data.obs[row].numpy()  # [T + 1, 2]
    inputs = all_inputs[row].numpy()  # input t: [T, 2]
    # the ball as the model sees it: the k real inputs, then its predictions (o_0 .. o_T)
    pred = np.concatenate([inputs, auto.pred_obs[row, -1:].numpy()])
    gates = None if auto.gates is None else (auto.gates[row] > 0).numpy()  # [T, L]
    latent = first = None
    if latents is not None:
        latent, _, first = latents  # h_t - h_0 at steps first .. T
        latent = latent[row].numpy()
    rec.log(f"{root}/table", rr.Boxes2D(mins=[(-1.0, -1.0)], sizes=[(2.0, 2.0)],
                                        colors=[(80, 160, 90)]), static=True)
    rings: list[np.ndarray] = []
    for t in range(len(real)):
        rec.set_time("step", sequence=t)
        rec.log(f"{root}/real/ball", rr.Points2D([real[t]], radii=0.03, colors=[_REAL]))
        rec.log(f"{root}/real/path", rr.LineStrips2D([real[: t + 1]], colors=[_REAL]))
        color = _GIVEN if t < k else _PRED
        rec.log(f"{root}/predicted/ball", rr.Points2D([pred[t]], radii=0.03, colors=[color]))
        rec.log(f"{root}/predicted/path", rr.LineStrips2D([pred[: t + 1]], colors=[_PRED]))
        rec.log(f"{root}/error", rr.Scalars(float(np.linalg.norm(pred[t] - real[t]))))
        for name, flags in data.events.items():
            rec.log(f"{root}/event/{name}", rr.Scalars(float(flags[row, t])))
        if gates is not None and t < len(inputs):
            rec.log(f"{root}/gates_open", rr.Scalars(float(gates[t].sum())))
            if gates[t].any():
                rings.append(inputs[t])
            if rings:
                rec.log(f"{root}/gate_open", rr.Points2D(np.stack(rings), radii=0.05,
                                                         colors=[_RING]))
        if latent is not None and t >= first:
            for i, h in enumerate(latent[t - first]):
                rec.log(f"{root}/latent/h{i}", rr.Scalars(float(h)))

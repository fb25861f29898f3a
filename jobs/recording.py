"""Rerun recordings of planning episodes (``gatelord plan --rerun OUT.rrd``).

Per episode ``e`` the recording holds, under ``episode_{e:03d}/``:

* ``world/scene/*`` - the static arena (rooms or field, stable, wall, gate, computer, goal,
  lever) as boxes and discs;
* ``world/true/{object}`` - the true position of every object at every env step (also the
  occluded sheep, read from the env's hidden state);
* ``world/plan/best/{object}`` and ``world/plan/elites/{object}`` - the predicted trajectory of
  the best plan and of a few elites as line strips (for an ensemble the members' mean);
* ``world/plan/members/m{i}/{object}`` - for an ensemble: member i's predicted trajectory of
  the best plan, and ``plan/member_std`` the members' disagreement on it (the std over members
  of the predicted observations, mean over the horizon and the observation dims);
* ``plan/best_cost``, ``plan/ms`` - the best plan's predicted cost and the planning time;
* ``env/{flag}`` - the hidden flags from ``info`` (0/1), e.g. ``controlled``, ``gate_open``;
* ``model/gates_open`` and ``model/latent/h{i}`` - for models with gates / latent states
  (GateL0RD): the number of gates open and each latent dimension after the real input of the
  step, as time series;
* with ``gatelord diagnose`` (:meth:`EpisodeRecorder.log_replay`): ``world/plan/real/{object}``
  - the best plan replayed in the ground-truth simulator from the true state, drawn darker over
  the imagined ``world/plan/best/{object}`` - and ``diagnose/{imagined_cost, real_cost,
  diverge_step}`` as time series (``diverge_step`` is -1 where the two do not diverge).

Time lines: ``step`` (env step within the episode) and ``env_step`` (across episodes).

Positions are drawn in 2D or 3D as the task's visuals give them: RRC and Shepherd in the
plane, Fetch in space (table, goal, gripper, object and the predicted trajectories - with
``gatelord diagnose`` also the replayed real ones - in metres).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from tasks.base import Task

_POINT_RADIUS = 0.04


def _points(rr, positions, **kwargs):
    """``rr.Points2D`` or ``rr.Points3D``, by the size of the positions' last axis."""
    kind = rr.Points3D if np.shape(positions)[-1] == 3 else rr.Points2D
    return kind(positions, **kwargs)


def _strips(rr, strips, **kwargs):
    """``rr.LineStrips2D`` or ``rr.LineStrips3D``."""
    kind = rr.LineStrips3D if np.shape(strips[0])[-1] == 3 else rr.LineStrips2D
    return kind(strips, **kwargs)


def _boxes(rr, mins, sizes, colors):
    """``rr.Boxes2D`` or ``rr.Boxes3D`` from min corners and sizes."""
    if len(mins[0]) == 3:
        centers = [
            tuple(m + z / 2 for m, z in zip(lo, sz, strict=True))
            for lo, sz in zip(mins, sizes, strict=True)
        ]
        half = [tuple(z / 2 for z in sz) for sz in sizes]
        return rr.Boxes3D(centers=centers, half_sizes=half, colors=colors)
    return rr.Boxes2D(mins=mins, sizes=sizes, colors=colors)


def member_disagreement(member_obs: Any) -> float:
    """The std over members of predicted observations ``[K, H, obs_dim]``, mean over H and dims.

    Non-finite entries (e.g. a masked sheep) are left out; ``nan`` if none is finite.
    """
    std = member_obs.std(0, correction=0)  # [H, obs_dim]
    finite = std[std.isfinite()]
    return float(finite.mean()) if finite.numel() else float("nan")


class EpisodeRecorder:
    """Write planning episodes of one task to an ``.rrd`` file.

    Args:
        task: the task being planned (must have ``visuals``).
        path: the ``.rrd`` file to write.
        application_id: Rerun application id shown in the viewer.
    """

    def __init__(self, task: Task, path: str | Path, application_id: str = "gatelord"):
        os.environ.setdefault("RERUN_DISABLE_ANALYTICS", "1")
        import rerun as rr

        if task.visuals is None:
            raise ValueError(f"EpisodeRecorder: task {task.name!r} has no visuals to record")
        self._rr = rr
        self.task = task
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(application_id)
        self.rec.save(str(self.path))
        self._episode = 0
        self._env_step = 0
        self._radius = _POINT_RADIUS  # arena units; metres / 4 for 3D scenes (set per episode)

    def _time(self, step: int) -> None:
        self.rec.set_time("step", sequence=step)
        self.rec.set_time("env_step", sequence=self._env_step)

    def start_episode(self, index: int, seed: int, env: Any) -> None:
        """Log the static scene and the start positions of episode ``index``."""
        rr, v = self._rr, self.task.visuals
        self._episode = index
        root = self._root
        scene = v.scene(env)
        centers = [c for c, _, _ in scene.discs.values()]
        self._radius = _POINT_RADIUS / 4 if centers and len(centers[0]) == 3 else _POINT_RADIUS
        for name, (mins, sizes, color) in scene.boxes.items():
            self.rec.log(
                f"{root}/world/scene/{name}",
                _boxes(rr, [mins], [sizes], [color]),
                static=True,
            )
        for name, (center, radius, color) in scene.discs.items():
            self.rec.log(
                f"{root}/world/scene/{name}",
                _points(rr, [center], radii=radius, colors=[color], labels=[name]),
                static=True,
            )
        self.rec.log(
            f"{root}/seed", rr.TextDocument(f"task {self.task.name}, seed {seed}"), static=True
        )
        self._time(0)
        self._log_true(env)

    @property
    def _root(self) -> str:
        return f"episode_{self._episode:03d}"

    def _log_true(self, env: Any) -> None:
        rr, v = self._rr, self.task.visuals
        for name, pos in v.true_positions(env).items():
            self.rec.log(
                f"{self._root}/world/true/{name}",
                _points(rr, [pos], radii=self._radius, colors=[v.colors[name]], labels=[name]),
            )

    def log_step(self, step: Any, env: Any) -> None:
        """Log one MPC step (a ``planner.StepRecord``) after the env has stepped."""
        rr, v = self._rr, self.task.visuals
        self._env_step += 1
        self._time(step.t + 1)
        root = self._root
        self._log_true(env)
        self.rec.log(f"{root}/plan/best_cost", rr.Scalars(float(step.plan.best_cost)))
        self.rec.log(f"{root}/plan/ms", rr.Scalars(float(step.plan_ms)))
        for key, value in step.info.items():
            if isinstance(value, bool | np.bool_):
                self.rec.log(f"{root}/env/{key}", rr.Scalars(float(value)))
        pred = step.prediction
        if pred is None:
            return
        obs = pred.obs.detach().cpu().numpy()  # [k, H, obs_dim]
        start = v.positions(step.obs[None, None])  # {obj: [1, 1, 2]}
        for name, traj in v.positions(obs).items():  # {obj: [k, H, 2]}
            strips = np.concatenate([np.repeat(start[name], len(traj), 0), traj], axis=1)
            strips = [s[np.isfinite(s).all(-1)] for s in strips]
            color = v.colors[name]
            self.rec.log(
                f"{root}/world/plan/best/{name}",
                _strips(rr, strips[:1], colors=[color], radii=self._radius / 4),
            )
            if len(strips) > 1:
                faded = tuple(int(c * 0.4 + 255 * 0.6) for c in color)
                self.rec.log(
                    f"{root}/world/plan/elites/{name}",
                    _strips(rr, strips[1:], colors=[faded], radii=self._radius / 8),
                )
        if getattr(pred, "member_obs", None) is not None:
            self._log_members(pred.member_obs, step.obs)
        if pred.gates is not None:
            gates = pred.gates[0, 0].detach().cpu().numpy()  # [L] at the executed real input
            self.rec.log(f"{root}/model/gates_open", rr.Scalars(float((gates > 0).sum())))
        if pred.latent is not None:
            latent = pred.latent[0, 0].detach().cpu().numpy()  # [L]
            for i, h in enumerate(latent):
                self.rec.log(f"{root}/model/latent/h{i}", rr.Scalars(float(h)))

    def _log_members(self, member_obs: Any, obs: np.ndarray) -> None:
        """Every member's imagined best plan (``member_obs`` ``[K, k, H, obs_dim]``)."""
        rr, v = self._rr, self.task.visuals
        best = member_obs[:, 0].detach().cpu().numpy()  # [K, H, obs_dim]
        self.rec.log(f"{self._root}/plan/member_std",
                     rr.Scalars(float(member_disagreement(member_obs[:, 0]))))
        start = v.positions(obs[None, None])  # {obj: [1, 1, 2]}
        for name, traj in v.positions(best).items():  # {obj: [K, H, 2]}
            strips = np.concatenate([np.repeat(start[name], len(traj), 0), traj], axis=1)
            faded = tuple(int(c * 0.7 + 255 * 0.3) for c in v.colors[name])
            for i, strip in enumerate(strips):
                self.rec.log(
                    f"{self._root}/world/plan/members/m{i}/{name}",
                    _strips(rr, [strip[np.isfinite(strip).all(-1)]], colors=[faded],
                            radii=self._radius / 8),
                )  # fmt: skip

    def log_replay(
        self, t: int, obs: np.ndarray, real_obs: np.ndarray, scalars: dict[str, float]
    ) -> None:
        """Log the real replay of step ``t``'s best plan next to its imagined trajectory.

        Call after :meth:`log_step` of the same step.

        Args:
            t: MPC step index.
            obs: ``[obs_dim]`` the observation the plan starts from (``o_t``).
            real_obs: ``[H, obs_dim]`` the ground truth's observations for the best plan.
            scalars: name -> value, logged as ``diagnose/{name}``.
        """
        rr, v = self._rr, self.task.visuals
        self._time(t + 1)
        root = self._root
        start = v.positions(obs[None])  # {obj: [1, 2]}
        for name, traj in v.positions(real_obs).items():  # {obj: [H, 2]}
            strip = np.concatenate([start[name], traj], axis=0)
            strip = strip[np.isfinite(strip).all(-1)]
            dark = tuple(int(c * 0.55) for c in v.colors[name])
            self.rec.log(
                f"{root}/world/plan/real/{name}",
                _strips(
                    rr, [strip], colors=[dark], radii=self._radius / 4, labels=[f"{name} (real)"]
                ),
            )
        for key, value in scalars.items():
            self.rec.log(f"{root}/diagnose/{key}", rr.Scalars(float(value)))

    def end_episode(self, record: Any) -> None:
        """Log the outcome of the episode (a ``planner.EpisodeRecord``)."""
        self.rec.log(
            f"{self._root}/outcome",
            self._rr.TextDocument(f"success={record.success} after {record.steps} steps"),
            static=True,
        )

    def close(self) -> None:
        """Flush and close the file."""
        self.rec.flush()
        self.rec.disconnect()

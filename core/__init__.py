"""The bottom floor: what every other package may import, and which imports none of them.

- :mod:`core.worlds`: the registry of worlds - one entry per world with its environment id,
  observation and action sizes, dataset kinds, model and training presets, evaluation event and
  planning task. Every per-world table of the toolkit is read from it.
- :mod:`core.files`: atomic writes of files and folders, file and settings hashes, JSON IO.
- :mod:`core.locks`: an exclusive lock on an output folder (sweeps, datasets, shard stores).
- :mod:`core.cluster`: starting or joining a Ray cluster with single-threaded workers.
- :mod:`core.noise`: colored (power-law) noise, shared by the data generators and the planner.
- :mod:`core.seeds`: the env-seed ranges of planning episodes (reported ones, selection's).
- :mod:`core.rng`: running an evaluation without disturbing the global random generators.

Nothing here imports torch, gymnasium or MuJoCo at module level.
"""

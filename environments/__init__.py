"""Partially observable worlds of the GateL0RD paper, their simulators and datasets.

Importing this package registers the Gymnasium id of every world of :mod:`core.worlds`
(``RobotRemoteControl-v0``, ``Shepherd-v0``, ``FetchPickAndPlacePO-v0`` - MuJoCo and
gymnasium-robotics are imported when it is made - and ``BilliardBall-v0``, MuJoCo, no actions)
with the registry's entry point and time limit. A world registered later (a test's toy world)
gets its id from :func:`register_envs`.
"""

from gymnasium.envs.registration import register, registry

from core.worlds import get_world, world_names


def register_envs() -> None:
    """Registers the Gymnasium id of every world in the registry that has none yet."""
    for name in world_names():
        world = get_world(name)
        if world.env_id not in registry:
            register(
                id=world.env_id,
                entry_point=world.entry_point,
                max_episode_steps=world.max_episode_steps,
            )


register_envs()

ENV_IDS = {name: get_world(name).env_id for name in world_names()}
"""World name -> Gymnasium id, of the worlds registered when this package was imported."""

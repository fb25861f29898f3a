"""Partially observable worlds of the GateL0RD paper, their simulators and datasets.

Importing this package registers the Gymnasium ids ``RobotRemoteControl-v0`` (50-step limit)
``Shepherd-v0`` (100-step limit), ``FetchPickAndPlacePO-v0`` (50-step limit; MuJoCo and
gymnasium-robotics are imported when it is made) and ``BilliardBall-v0`` (50-step limit, MuJoCo,
no actions).
"""

from gymnasium.envs.registration import register, registry

if "RobotRemoteControl-v0" not in registry:
    register(
        id="RobotRemoteControl-v0",
        entry_point="environments.robot_remote_control:RobotRemoteControlEnv",
        max_episode_steps=50,
    )
if "Shepherd-v0" not in registry:
    register(
        id="Shepherd-v0",
        entry_point="environments.shepherd:ShepherdEnv",
        max_episode_steps=100,
    )

if "FetchPickAndPlacePO-v0" not in registry:
    register(
        id="FetchPickAndPlacePO-v0",
        entry_point="environments.fetch:FetchPickAndPlacePOEnv",
        max_episode_steps=50,
    )

if "BilliardBall-v0" not in registry:
    register(
        id="BilliardBall-v0",
        entry_point="environments.billiard:BilliardBallEnv",
        max_episode_steps=50,
    )

ENV_IDS = {
    "rrc": "RobotRemoteControl-v0",
    "shepherd": "Shepherd-v0",
    "fetch": "FetchPickAndPlacePO-v0",
    "billiard": "BilliardBall-v0",
}

"""The six-tank aircraft fuel-transfer plant: parameters, faults, reward and the Gymnasium environment.

Importing the package registers ``FuelTanks-v0``: ``gymnasium.make("FuelTanks-v0", fault=9)`` gives a
:class:`simulator.env.FuelTanksEnv` and ``gymnasium.make_vec("FuelTanks-v0", num_envs=64,
vectorization_mode="vector_entry_point")`` the batched :class:`simulator.vector.FuelTanksVectorEnv`.
"""

from gymnasium.envs.registration import register, registry

from simulator.episode import MAX_EPISODE_STEPS

ENV_ID = "FuelTanks-v0"

if ENV_ID not in registry:
    # The environment truncates itself at 300 steps (so that FuelTanksEnv used directly behaves the same);
    # max_episode_steps is recorded on the spec for tools that read it.
    register(
        id=ENV_ID,
        entry_point="simulator.env:FuelTanksEnv",
        vector_entry_point="simulator.vector:make_vector_env",
        max_episode_steps=MAX_EPISODE_STEPS,
    )

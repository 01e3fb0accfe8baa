"""The simulator: unicycle dynamics, geometry, obstacle layouts, observations, rewards and
:class:`~formation.sim.env.FormationEnv`, the batched TorchRL environment."""

"""The classical controller's follower actions as labels beside every observation.

:class:`ClassicalFollowerLabels` is a TorchRL transform for a
:class:`~formation.sim.env.FormationEnv`: at every reset and step it writes ``("followers",
"teacher_action")`` ``(B, N, 2)``, what the classical controller's followers
(:meth:`~formation.control.classical.ClassicalController.follower_actions`) would do in that state,
in the env's action units (omega / follower_max_turn_rate, a / follower_max_accel, in
[-1, 1]). The recipe stores it with each transition, and its follower loss pulls the actor
towards it (``loss.teacher_weight``, :mod:`formation.training.losses`): a teacher that reads
the whole obstacle map, for a student that acts on its local observation alone.
"""

from __future__ import annotations

from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import Transform

from formation.control.classical import ClassicalController

__all__ = ["TEACHER_KEY", "ClassicalFollowerLabels"]

TEACHER_KEY = ("followers", "teacher_action")
"""Where :class:`ClassicalFollowerLabels` writes the classical followers' actions."""


class ClassicalFollowerLabels(Transform):
    """Writes ``("followers", "teacher_action")``: the classical followers' action in each state.

    Args:
        env: the :class:`~formation.sim.env.FormationEnv` this transform's ``TransformedEnv``
            wraps (the controller reads its current obstacles and formation).
    """

    def __init__(self, env) -> None:
        super().__init__(in_keys=[], out_keys=[TEACHER_KEY])
        self._controller = ClassicalController(env)

    def _label(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(TEACHER_KEY, self._controller.follower_actions(tensordict))
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._label(next_tensordict)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        if mask is None or bool(mask.all()):
            return self._label(tensordict_reset)
        # A partial reset: EnvBase.reset keeps the other envs' entries from its input (as
        # FormationEnv's own partial reset relies on), so only the reset envs are labelled;
        # the other rows stay zero and are never read.
        envs = mask.reshape(-1).nonzero().squeeze(-1)
        slot = tensordict_reset.get(("followers", "slot"))  # (B, N, 2)
        labels = slot.new_zeros(slot.shape)
        if envs.numel():
            labels[envs] = self._controller.follower_actions(tensordict_reset, envs=envs)
        tensordict_reset.set(TEACHER_KEY, labels)
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        followers = observation_spec["followers"]
        shape = (*followers.shape, 2)
        followers[TEACHER_KEY[1]] = Bounded(-1.0, 1.0, shape, device=followers.device)
        return observation_spec

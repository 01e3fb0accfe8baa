"""The classical controller's follower actions as labels beside every observation.

:class:`ClassicalFollowerLabels` is a TorchRL transform for a
:class:`~formation.env.FormationEnv`: at every reset and step it writes ``("followers",
"teacher_action")`` ``(B, N, 2)``, what the classical controller's followers
(:meth:`~formation.controllers.ClassicalController.follower_actions`) would do in that state,
in the env's action units (omega / follower_max_turn_rate, a / follower_max_accel, in
[-1, 1]). The recipe stores it with each transition, and its follower loss pulls the actor
towards it (``loss.teacher_weight``, :mod:`formation.losses`): a teacher that reads the whole
obstacle map, for a student that acts on its local observation alone.

:class:`TeacherActionMix` goes one step further during collection: with a share that falls
linearly to zero, a follower *executes* the label instead of its actor's action (each follower
and step drawn independently; the exploration noise is added after it), so that the replay
buffer holds, early in training, the states a good follower reaches (the mixture policy of
DAgger, Ross et al. 2011).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import ExplorationType, exploration_type

from formation.controllers import ClassicalController

__all__ = ["TEACHER_KEY", "ClassicalFollowerLabels", "TeacherActionMix"]

TEACHER_KEY = ("followers", "teacher_action")
"""Where :class:`ClassicalFollowerLabels` writes the classical followers' actions."""


class ClassicalFollowerLabels(Transform):
    """Writes ``("followers", "teacher_action")``: the classical followers' action in each state.

    Args:
        env: the :class:`~formation.env.FormationEnv` this transform's ``TransformedEnv`` wraps
            (the controller reads its current obstacles and formation).
        **controller_kwargs: passed to :class:`~formation.controllers.ClassicalController`.
    """

    def __init__(self, env, **controller_kwargs) -> None:
        super().__init__(in_keys=[], out_keys=[TEACHER_KEY])
        self._controller = ClassicalController(env, **controller_kwargs)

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


class TeacherActionMix(TensorDictModuleBase):
    """Replaces a share of the followers' actions by the teacher's, during exploration only.

    Placed between the follower actor and its exploration noise: each follower's action
    ``(B, N, 2)`` becomes ``teacher_key``'s with probability ``share`` (one uniform draw from
    torch's global generator per follower and step, as the noise draws), under
    ``ExplorationType.RANDOM`` (the collector's); a deterministic policy (evaluation,
    validation) passes the actor's action through. ``step`` lowers the share linearly from
    ``share_init`` to 0 over ``annealing_num_steps`` calls, as
    :class:`~torchrl.modules.AdditiveGaussianModule` anneals its sigma; a share of 0 draws
    nothing, so the random stream is then that of a policy without this module.

    Args:
        share_init: the share of follower steps that execute the teacher's action at first, in
            ``[0, 1]``.
        annealing_num_steps: ``step`` calls until the share is 0, ``>= 1``.
        action_key: the followers' action, ``(B, N, 2)`` in [-1, 1].
        teacher_key: the teacher's action, the same shape
            (:class:`ClassicalFollowerLabels` writes it).
    """

    def __init__(
        self,
        share_init: float,
        annealing_num_steps: int,
        action_key: NestedKey = ("followers", "action"),
        teacher_key: NestedKey = TEACHER_KEY,
    ) -> None:
        super().__init__()
        if not 0.0 <= share_init <= 1.0:
            raise ValueError(f"share_init must lie in [0, 1], got {share_init}")
        if annealing_num_steps < 1:
            raise ValueError(f"annealing_num_steps must be >= 1, got {annealing_num_steps}")
        self.in_keys = [action_key, teacher_key]
        self.out_keys = [action_key]
        self.action_key, self.teacher_key = action_key, teacher_key
        self.share_init = float(share_init)
        self.annealing_num_steps = int(annealing_num_steps)
        self.register_buffer("share", torch.tensor(float(share_init)))

    def step(self, frames: int = 1) -> None:
        """Lowers the share by ``frames`` of its ``annealing_num_steps`` steps (not below 0)."""
        fall = self.share_init / self.annealing_num_steps * frames
        self.share.copy_((self.share - fall).clamp_min(0.0))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if exploration_type() not in (ExplorationType.RANDOM, None) or not self.share > 0:
            return tensordict
        action = tensordict.get(self.action_key)
        teacher = tensordict.get(self.teacher_key)
        if teacher.shape != action.shape:
            raise ValueError(
                f"{self.teacher_key!r} has shape {tuple(teacher.shape)}, the action "
                f"{tuple(action.shape)}"
            )
        executed = torch.rand(action.shape[:-1], device=action.device) < self.share
        tensordict.set(self.action_key, torch.where(executed.unsqueeze(-1), teacher, action))
        return tensordict

"""The recipe's DDPG loss: TorchRL's :class:`~torchrl.objectives.DDPGLoss` with a penalty on the
actor's pre-tanh output, and its soft target update in one fused operation.

A deterministic actor whose pre-tanh output grows large gets almost no gradient through its
tanh: its action stays at the end of the range whatever the critic says. Adding
``weight × mean(pre-tanh output²)`` to the actor loss keeps the output off the tanh's flat
ends (the recipe's ``loss.preactivation_weight.<group>``, docs/training.md).

The penalty reads the pre-tanh output of the actor forward pass that ``DDPGLoss.loss_actor``
already makes, so it costs no second forward pass. The same pass gives the action for the
optional teacher term, ``teacher_weight × mean((action - teacher action)²)``, the teacher's
action stored with each transition (``loss.teacher_weight``, :mod:`formation.training.teacher`).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import DDPGLoss, SoftUpdate

__all__ = ["ForeachSoftUpdate", "PreactivationPenaltyDDPGLoss", "group_keys"]


def group_keys(group: str) -> dict[str, NestedKey]:
    """The ``DDPGLoss.set_keys`` arguments of one agent group: its state-action value, reward,
    done, terminated and TD-error keys under ``group`` (the env's per-group done flags have
    the shape of the group's reward, as ``DDPGLoss`` needs)."""
    return {
        "state_action_value": (group, "state_action_value"),
        "reward": (group, "reward"),
        "done": (group, "done"),
        "terminated": (group, "terminated"),
        "priority": (group, "td_error"),
    }


class PreactivationPenaltyDDPGLoss(DDPGLoss):
    """``DDPGLoss`` whose actor loss adds ``preactivation_weight × mean(pre-tanh output²)``.

    Args:
        actor_network: the deterministic actor; one of its modules writes
            ``preactivation_key`` (the pre-tanh output) before its tanh writes the action, as a
            :func:`formation.models.make_actor` actor does at ``(group, "param")``.
        value_network: the critic, as for ``DDPGLoss``.
        preactivation_key: where ``actor_network`` writes its pre-tanh output.
        preactivation_weight: the penalty's weight, ``>= 0``; 0 gives ``DDPGLoss``'s actor loss
            unchanged.
        teacher_key: where each sampled transition holds the teacher's action (the shape of the
            actor's action); None: no teacher term.
        teacher_weight: the teacher term's weight, ``>= 0`` (``> 0`` needs ``teacher_key``).
        **kwargs: passed to ``DDPGLoss`` (``delay_actor``, ``delay_value``, ...).

    The loss's output gains ``loss_preactivation``: the (detached) mean square of the pre-tanh
    output on the batch, whatever the weight; the mean runs over every element (batch, agents,
    action dimensions); with a ``teacher_key``, also ``loss_teacher``, the (detached) mean square
    of action minus teacher action. ``loss_actor`` already includes both weighted terms.
    """

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        value_network: TensorDictModuleBase,
        *,
        preactivation_key: NestedKey,
        preactivation_weight: float,
        teacher_key: NestedKey | None = None,
        teacher_weight: float = 0.0,
        **kwargs,
    ) -> None:
        if not preactivation_weight >= 0:  # also rejects NaN
            raise ValueError(f"preactivation_weight must be >= 0, got {preactivation_weight}")
        if not teacher_weight >= 0:
            raise ValueError(f"teacher_weight must be >= 0, got {teacher_weight}")
        if teacher_weight > 0 and teacher_key is None:
            raise ValueError("teacher_weight > 0 needs a teacher_key")
        if preactivation_key not in actor_network.out_keys:
            raise ValueError(
                f"the actor writes no {preactivation_key!r}; its outputs are "
                f"{actor_network.out_keys}"
            )
        super().__init__(actor_network, value_network, **kwargs)
        self.preactivation_key = preactivation_key
        self.preactivation_weight = float(preactivation_weight)
        self.teacher_key = teacher_key
        self.teacher_weight = float(teacher_weight)
        self._action_key = actor_network.out_keys[-1]

    def loss_actor(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``DDPGLoss.loss_actor`` plus the weighted penalty, with ``loss_preactivation``."""
        outputs = []
        hook = self.actor_network.register_forward_hook(
            lambda _module, _args, out: outputs.append(out)
        )
        try:
            loss, metadata = super().loss_actor(tensordict)
        finally:
            hook.remove()
        if len(outputs) != 1:  # a TorchRL whose loss_actor no longer runs the actor once
            raise RuntimeError(
                f"DDPGLoss.loss_actor ran the actor {len(outputs)} times, expected once"
            )
        penalty = outputs[0].get(self.preactivation_key).square().mean()
        if self.preactivation_weight > 0:
            loss = loss + self.preactivation_weight * penalty
        metadata["loss_preactivation"] = penalty.detach()
        if self.teacher_key is not None:
            teacher = tensordict.get(self.teacher_key)
            gap = (outputs[0].get(self._action_key) - teacher).square().mean()
            if self.teacher_weight > 0:
                loss = loss + self.teacher_weight * gap
            metadata["loss_teacher"] = gap.detach()
        return loss, metadata


class ForeachSoftUpdate(SoftUpdate):
    """TorchRL's :class:`~torchrl.objectives.SoftUpdate` whose ``step`` is one fused
    ``lerp`` over every target tensor (``target += tau * (source - target)``).

    ``SoftUpdate.step`` walks its sources and targets as TensorDicts, a few Python calls per
    tensor, on every gradient update; this class takes the same source and target tensors
    once, when the updater initialises (the loss's parameters and target buffers, which the
    optimisers and ``load_state_dict`` change in place), and updates them all in one
    ``torch._foreach_lerp_``. Same arithmetic, the same targets: only the number of Python
    calls changes.

    Takes ``SoftUpdate``'s arguments (``loss_module``, and ``tau`` or ``eps``).
    """

    def init_(self) -> None:
        super().init_()  # SoftUpdate's constructor calls it: the lists exist before any step
        self._flat_sources, self._flat_targets = [], []
        for key, source in self._sources.items(True, True):
            key = key if isinstance(key, tuple) else (key,)
            self._flat_sources.append(source.data)
            self._flat_targets.append(self._targets.get(("target_" + key[0], *key[1:])).data)

    def step(self) -> None:
        with torch.no_grad():
            torch._foreach_lerp_(self._flat_targets, self._flat_sources, 1 - self.eps)

"""The recipe's DDPG learners: per agent group an actor, a critic, exploration noise, a loss, a
soft target update, an Adam pair and a replay buffer.

The two groups (``formation.models.GROUPS``: the leader, the followers) learn independently:
each has one actor and one critic shared by all its vehicles, acting on local observations
(``formation.models.make_actor``), so the follower policy learned on one formation drives
formations of any size. :func:`make_training_env` builds the env they train in,
:func:`make_learners` the learners and the exploration policy the collector runs, and
:func:`update_groups` takes one iteration's gradient steps of both.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.envs import ExplorationType, RewardSum, TransformedEnv, set_exploration_type
from torchrl.modules import AdditiveGaussianModule, set_recurrent_mode
from torchrl.objectives import ValueEstimators

from formation.config import EnvConfig
from formation.models import GROUPS, NetworkConfig, make_actor, make_critic
from formation.sim.env import FormationEnv
from formation.training.losses import ForeachSoftUpdate, PreactivationPenaltyDDPGLoss, group_keys
from formation.training.teacher import TEACHER_KEY, ClassicalFollowerLabels

__all__ = [
    "GroupLearner",
    "update_groups",
    "group_threads",
    "make_training_env",
    "make_learners",
    "make_exploration",
    "annealing_steps",
    "make_loss",
    "group_batch",
]


def make_training_env(
    formation: str,
    num_envs: int,
    seed: int,
    config: EnvConfig,
    device: str = "cpu",
    teacher: bool = True,
) -> TransformedEnv:
    """``num_envs`` copies of ``formation`` stepped as one batch, in the physics ``config``.

    The env also writes ``(group, "episode_reward")`` (each vehicle's running return, for the
    learning curves) and, with ``teacher``, ``TEACHER_KEY``: the classical followers' action in
    each state (:class:`~formation.training.teacher.ClassicalFollowerLabels`).
    """
    env = FormationEnv(formation, num_envs=num_envs, seed=seed, device=device, config=config)
    transformed = TransformedEnv(
        env,
        RewardSum(in_keys=[(g, "reward") for g in GROUPS], reset_keys=["_reset"] * len(GROUPS)),
    )
    if teacher:
        transformed.append_transform(ClassicalFollowerLabels(env))
    return transformed


def group_batch(batch: TensorDictBase, group: str, teacher: bool = False) -> TensorDictBase:
    """The transitions one group's loss needs, flattened over envs and time (``teacher``: with
    the followers' ``TEACHER_KEY`` too)."""
    keys = [(group, "observation"), (group, "action")] + [
        ("next", group, k) for k in ("observation", "reward", "done", "terminated")
    ]
    if teacher:
        keys.append(TEACHER_KEY)
    return batch.select(*keys).reshape(-1)


def make_loss(
    group: str,
    actor: TensorDictModuleBase,
    critic: TensorDictModuleBase,
    *,
    gamma: float,
    preactivation_weight: float,
    teacher_weight: float = 0.0,
) -> PreactivationPenaltyDDPGLoss:
    """One group's DDPG loss (``docs/task.md``, *Training*: TD(0) with a target actor and a
    target critic), its keys under ``group``; ``teacher_weight > 0`` adds the teacher term on
    ``TEACHER_KEY`` (the followers')."""
    loss = PreactivationPenaltyDDPGLoss(
        actor,
        critic,
        preactivation_key=actor[0].out_keys[0],  # the MLP's output, before the tanh
        preactivation_weight=preactivation_weight,
        teacher_key=TEACHER_KEY if teacher_weight > 0 else None,
        teacher_weight=teacher_weight,
        delay_actor=True,
        delay_value=True,
    )
    loss.set_keys(**group_keys(group))
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    return loss


def annealing_steps(iterations: int, annealing_fraction: float) -> int:
    """The noise's annealing length, iterations: ``annealing_fraction`` of the run's."""
    return max(1, int(annealing_fraction * iterations))


def make_exploration(
    base: FormationEnv,
    actors: Mapping[str, TensorDictModuleBase],
    *,
    sigma_init: float,
    sigma_end: float,
    annealing_num_steps: int,
    device: str = "cpu",
) -> tuple[dict[str, AdditiveGaussianModule], TensorDictSequential]:
    """Each group's Gaussian noise and the exploration policy: per group its actor, then its
    noise (no random draw: the actors are given, the noise's buffers are constants).

    The trainer builds it on its own actors; a collector worker builds the same structure
    (:class:`~formation.training.collectors.PolicyFactory`) and receives the trainer's weights,
    the noise's ``sigma`` buffers included.
    """
    noise = {
        g: AdditiveGaussianModule(
            spec=base.full_action_spec_unbatched[g, "action"],
            sigma_init=sigma_init,
            sigma_end=sigma_end,
            annealing_num_steps=annealing_num_steps,
            action_key=(g, "action"),
            device=device,
        )
        for g in GROUPS
    }
    explore = TensorDictSequential(*(TensorDictSequential(actors[g], noise[g]) for g in GROUPS))
    return noise, explore


@dataclass
class GroupLearner:
    """One agent group's DDPG.

    Attributes:
        group: the agent group (``"leader"`` or ``"followers"``).
        actor: the deterministic actor, observation -> action in [-1, 1].
        critic: the state-action value.
        noise: Gaussian exploration noise on the action, annealed once per iteration.
        loss: the DDPG loss (its target networks included).
        updater: the soft target update after every gradient step.
        optimizers: ``{"loss_actor": Adam, "loss_value": Adam}`` (fused kernels).
        buffer: the replay buffer of this group's transitions.
        updates_per_batch: gradient steps per iteration.
        max_grad_norm: each gradient is clipped to this norm (0: not clipped).
        teacher: whether the transitions carry ``TEACHER_KEY``.
    """

    group: str
    actor: TensorDictModuleBase
    critic: TensorDictModuleBase
    noise: AdditiveGaussianModule
    loss: PreactivationPenaltyDDPGLoss
    updater: ForeachSoftUpdate
    optimizers: dict[str, torch.optim.Optimizer]
    buffer: TensorDictReplayBuffer
    updates_per_batch: int
    max_grad_norm: float
    teacher: bool = False

    def gradient_step(self, sample: TensorDictBase) -> TensorDictBase:
        """One clipped Adam step of the actor and one of the critic on ``loss(sample)``, then
        the soft target update; returns the loss's output."""
        values = self.loss(sample)
        for name, opt in self.optimizers.items():
            values[name].backward()
            if self.max_grad_norm > 0:
                torch.nn.utils.clip_grad_norm_(
                    opt.param_groups[0]["params"], self.max_grad_norm, foreach=True
                )
            opt.step()
            opt.zero_grad()
        self.updater.step()
        return values

    def store(self, batch: TensorDictBase) -> None:
        """Adds ``batch`` (one iteration's collection) to this group's replay buffer."""
        self.buffer.extend(group_batch(batch, self.group, self.teacher))

    def draw(self) -> list[TensorDictBase]:
        """The samples of one iteration's gradient steps, ``updates_per_batch`` batches drawn
        from the replay buffer now (with its generator: torch's global one)."""
        return [self.buffer.sample() for _ in range(self.updates_per_batch)]

    def learn(self, samples: Sequence[TensorDictBase]) -> dict[str, float]:
        """One gradient step per sample, then the noise's annealing step.

        Returns:
            The scalars to log: the last step's losses (``loss/<group>/...``) and the noise's
            sigma (``train/<group>/sigma``).
        """
        group = self.group
        for sample in samples:
            values = self.gradient_step(sample)
        # the last step's losses, read once (each read is a host sync on a GPU)
        values = values.detach()
        row = {
            f"loss/{group}/actor": float(values["loss_actor"]),
            f"loss/{group}/preactivation": float(values["loss_preactivation"]),
        }
        if "loss_teacher" in values:
            row[f"loss/{group}/teacher"] = float(values["loss_teacher"])
        row[f"loss/{group}/value"] = float(values["loss_value"])
        self.noise.step(1)
        row[f"train/{group}/sigma"] = float(self.noise.sigma)
        return row

    def state_dict(self) -> dict:
        """What a resume restores: the loss (networks and targets), optimisers, noise."""
        return {
            "loss": self.loss.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
            "sigma": self.noise.sigma.detach().clone(),
        }

    def load_state_dict(self, state: Mapping) -> None:
        """Restores :meth:`state_dict`'s output; the optimisers keep the fused kernel."""
        self.loss.load_state_dict(state["loss"])
        for name, opt in self.optimizers.items():
            opt.load_state_dict(state["optimizers"][name])
            for group in opt.param_groups:  # an older checkpoint may name another kernel
                group["fused"] = True
        self.noise.sigma.copy_(state["sigma"])


@contextlib.contextmanager
def group_threads(parallel: bool = True) -> Iterator[ThreadPoolExecutor | None]:
    """The pool :func:`update_groups` runs the groups on: a thread per agent group, each with
    one intra-op thread (the two groups already keep two cores busy); None without
    ``parallel`` (the groups learn one after the other in the calling thread)."""
    if not parallel:
        yield None
        return
    with ThreadPoolExecutor(
        len(GROUPS), "group-learner", initializer=torch.set_num_threads, initargs=(1,)
    ) as pool:
        yield pool


def update_groups(
    learners: Mapping[str, GroupLearner],
    batch: TensorDictBase,
    learn: bool = True,
    pool: Executor | None = None,
) -> dict[str, float]:
    """One iteration of both groups: store ``batch`` in each replay buffer and, with ``learn``,
    take each group's gradient steps.

    Every sample is drawn in the calling thread, the leader's then the followers' (the order
    of one group after the other), so torch's generator is consumed the same way whether the
    groups then learn one after the other (``pool`` None) or side by side on ``pool``'s threads
    (:func:`group_threads`; the leader's steps start while the followers' samples are drawn).
    The groups share no tensor and the steps draw nothing: the same weights bit for bit, faster
    where the machine has a core for each.

    Returns:
        Both groups' scalars to log (:meth:`GroupLearner.learn`); none without ``learn``.
    """
    for g in GROUPS:
        learners[g].store(batch)
    if not learn:
        return {}
    if pool is None:
        rows = [learners[g].learn(learners[g].draw()) for g in GROUPS]
    else:
        # Each loss sets the process-wide exploration type and recurrent mode on entry and
        # restores them on exit; holding both here keeps two threads' restores from leaving
        # them changed.
        with set_exploration_type(ExplorationType.DETERMINISTIC), set_recurrent_mode(True):
            futures = [pool.submit(learners[g].learn, learners[g].draw()) for g in GROUPS]
            rows = [f.result() for f in futures]
    return {k: v for row in rows for k, v in row.items()}


def make_learners(
    env: TransformedEnv,
    net: NetworkConfig,
    *,
    iterations: int,
    sigma_init: float,
    sigma_end: float,
    annealing_fraction: float,
    gamma: float,
    tau: float,
    preactivation_weight: Mapping[str, float],
    teacher_weight: float,
    actor_lr: float,
    critic_lr: float,
    max_grad_norm: float,
    updates_per_batch: int,
    memory_size: int,
    batch_size: int,
    device: str = "cpu",
) -> tuple[dict[str, GroupLearner], TensorDictSequential]:
    """The learners of both groups and the exploration policy (actor, then noise, per group).

    Args:
        env: the training env (:func:`make_training_env`).
        net: the actors' and critics' sizes.
        iterations: the run's collector iterations; the noise falls linearly from
            ``sigma_init`` to ``sigma_end`` over ``annealing_fraction`` of them.
        gamma, tau: the discount and the soft update's rate.
        preactivation_weight: ``{group: weight}`` of the pre-tanh penalty.
        teacher_weight: the followers' teacher term (0: none).
        actor_lr, critic_lr: Adam's learning rates.
        max_grad_norm: gradient clipping (0: none).
        updates_per_batch: gradient steps per group and iteration.
        memory_size, batch_size: each replay buffer's capacity and sample size, transitions.
        device: where the buffers live.

    The networks are drawn from torch's global generator (every actor, then every critic),
    and materialised by one exploration step on ``env.reset()``.
    """
    base = env.base_env
    actors = {g: make_actor(base, g, net) for g in GROUPS}
    critics = {g: make_critic(base, g, net) for g in GROUPS}
    noise, explore = make_exploration(
        base,
        actors,
        sigma_init=sigma_init,
        sigma_end=sigma_end,
        annealing_num_steps=annealing_steps(iterations, annealing_fraction),
        device=device,
    )
    with torch.no_grad():  # materialise every network once on a real TensorDict
        explore(env.reset())
    learners = {}
    for g in GROUPS:
        taught = g == "followers" and teacher_weight > 0
        loss = make_loss(
            g,
            actors[g],
            critics[g],
            gamma=gamma,
            preactivation_weight=preactivation_weight[g],
            teacher_weight=teacher_weight if taught else 0.0,
        )
        learners[g] = GroupLearner(
            group=g,
            actor=actors[g],
            critic=critics[g],
            noise=noise[g],
            loss=loss,
            updater=ForeachSoftUpdate(loss, tau=tau),
            optimizers={
                "loss_actor": torch.optim.Adam(
                    loss.actor_network_params.flatten_keys().values(), lr=actor_lr, fused=True
                ),
                "loss_value": torch.optim.Adam(
                    loss.value_network_params.flatten_keys().values(), lr=critic_lr, fused=True
                ),
            },
            buffer=TensorDictReplayBuffer(
                storage=LazyTensorStorage(memory_size, device=device),
                sampler=RandomSampler(),
                batch_size=batch_size,
            ),
            updates_per_batch=updates_per_batch,
            max_grad_norm=max_grad_norm,
            teacher=taught,
        )
    return learners, explore

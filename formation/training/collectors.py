"""The recipe's collectors: one in the training process, K worker processes, or a Ray cluster.

All three are TorchRL's own collectors; this module only chooses one and builds its pieces:

- ``collector.workers=1`` (the default): one :class:`~torchrl.collectors.Collector` that steps
  the training env in the training process, between the gradient steps.
- ``collector.workers=K``: K processes, each a ``Collector`` on its own env of
  ``env.num_envs / K`` formations: :class:`~torchrl.collectors.MultiSyncCollector`
  (``collector.sync=true``: every iteration stacks one batch of each worker, collected with the
  weights of the iteration before) or :class:`~torchrl.collectors.MultiAsyncCollector`
  (``sync=false``: the workers keep collecting while the trainer learns, each iteration is one
  worker's batch, collected with whatever weights that worker had last).
- ``collector.backend=ray``: :class:`~torchrl.collectors.distributed.RayCollector`, K remote
  ``Collector`` actors on a Ray cluster (``collector.ray``), sync or async alike.

Workers build their env and their exploration policy from :class:`EnvFactory` and
:class:`PolicyFactory`, plain picklable data importable at module level (as TorchRL's process
and Ray workers require); the trainer's weights (the actors' and the noise's ``sigma``) reach
them through TorchRL's weight-sync schemes (:func:`update_weights`). Each worker's env and torch
generator are seeded by TorchRL's ``set_seed``, distinctly per worker, from
:func:`worker_seed` (the run seed and the iteration the collector starts at).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.collectors import BaseCollector, Collector, MultiAsyncCollector, MultiSyncCollector
from torchrl.envs import TransformedEnv
from torchrl.weight_update import MultiProcessWeightSyncScheme

from formation.config import EnvConfig
from formation.models import GROUPS, NetworkConfig, make_actor
from formation.sim.env import FormationEnv
from formation.training.learner import make_exploration, make_training_env

__all__ = [
    "RayOptions",
    "CollectorOptions",
    "EnvFactory",
    "PolicyFactory",
    "worker_seed",
    "make_collector",
    "update_weights",
]


@dataclass(frozen=True)
class RayOptions:
    """``collector.ray``: where the Ray cluster is and what each collector actor asks of it.

    Attributes:
        address: ``ray.init``'s address: ``None`` for Ray's default (the cluster started on this
            machine with ``ray start``, if any, else a new local instance), ``"auto"`` for a
            running cluster (an error without one), ``"ray://host:10001"`` for a remote one.
        num_cpus: CPUs each collector actor reserves.
        num_gpus: GPUs each collector actor reserves.
        memory_mb: memory each collector actor reserves, MiB (0: none reserved).
    """

    address: str | None = None
    num_cpus: float = 1.0
    num_gpus: float = 0.0
    memory_mb: int = 0

    def remote_config(self) -> dict:
        """The resources of one actor, as ``ray.remote`` takes them."""
        config = {"num_cpus": self.num_cpus, "num_gpus": self.num_gpus}
        if self.memory_mb > 0:
            config["memory"] = self.memory_mb * 1024**2
        return config


@dataclass(frozen=True)
class CollectorOptions:
    """``collector.workers``, ``collector.sync``, ``collector.backend`` and ``collector.ray``."""

    workers: int = 1
    sync: bool = True
    backend: str = "local"
    ray: RayOptions = field(default_factory=RayOptions)

    @property
    def in_process(self) -> bool:
        """Whether the training process steps the env itself (today's single collector)."""
        return self.backend == "local" and self.workers == 1


@dataclass(frozen=True)
class EnvFactory:
    """Builds a worker's training env (:func:`~formation.training.learner.make_training_env`,
    the teacher's labels included): ``num_envs`` formations of ``formation`` in ``config``.

    ``seed`` seeds the env at construction; the collector then seeds it again through
    ``set_seed`` (:func:`worker_seed`), so that each worker's differs. ``steps_taken``: the
    steps the run's envs have taken before (a resumed run's, for the training noise's fade).
    """

    formation: str
    num_envs: int
    config: EnvConfig
    seed: int = 0
    device: str = "cpu"
    teacher: bool = True
    steps_taken: int = 0

    def __call__(self) -> TransformedEnv:
        env = make_training_env(
            self.formation,
            self.num_envs,
            self.seed,
            self.config,
            device=self.device,
            teacher=self.teacher,
        )
        env.base_env.steps_taken = self.steps_taken
        return env


@dataclass(frozen=True)
class PolicyFactory:
    """Builds a worker's exploration policy: the trainer's structure (each group's actor, then
    its Gaussian noise; :func:`~formation.training.learner.make_exploration`) with weights of
    its own, which the first :func:`update_weights` replaces by the trainer's. Building it never
    changes the caller's torch random state."""

    formation: str
    config: EnvConfig
    network: NetworkConfig
    sigma_init: float
    sigma_end: float
    annealing_num_steps: int
    device: str = "cpu"

    def __call__(self) -> TensorDictSequential:
        with torch.random.fork_rng(devices=[]):
            base = FormationEnv(self.formation, num_envs=1, config=self.config, device=self.device)
            actors = {g: make_actor(base, g, self.network) for g in GROUPS}
            _, explore = make_exploration(
                base,
                actors,
                sigma_init=self.sigma_init,
                sigma_end=self.sigma_end,
                annealing_num_steps=self.annealing_num_steps,
                device=self.device,
            )
            with torch.no_grad():  # materialise the networks, as the trainer's are
                explore(base.reset())
        return explore


def worker_seed(seed: int, iteration: int) -> int:
    """The seed TorchRL's ``set_seed`` gives the first worker (the others get the next seeds
    of its chain): from the run ``seed`` and the ``iteration`` the collector starts at, so that a
    resumed run does not replay the start of its environments' streams.

    Example:
        >>> worker_seed(0, 0) == worker_seed(0, 0), worker_seed(0, 0) == worker_seed(0, 5)
        (True, False)
    """
    return int(np.random.SeedSequence([seed, iteration]).generate_state(1)[0])


def make_collector(
    options: CollectorOptions,
    env: TransformedEnv,
    explore: TensorDictSequential,
    *,
    env_factory: EnvFactory,
    policy_factory: PolicyFactory,
    frames_per_batch: int,
    total_frames: int,
    init_random_frames: int,
    seed: int,
    iteration: int = 0,
    device: str = "cpu",
    num_threads: int | None = None,
) -> BaseCollector:
    """The collector of ``options``, yielding ``frames_per_batch`` frames per iteration.

    Args:
        options: which collector, how many workers.
        env: the training process's env (the collector's env with one in-process worker;
            with workers, their envs start at its ``steps_taken``).
        explore: the trainer's exploration policy (run in process, or the weights' source).
        env_factory: a worker's env, ``env.num_envs / workers`` formations.
        policy_factory: a worker's policy.
        frames_per_batch: frames per iteration, all workers together.
        total_frames: frames to collect.
        init_random_frames: first frames with uniform random actions.
        seed: the run seed; ``iteration``: the iteration the run is at (a resume's).
        device: the collector's device.
        num_threads: the training process's torch threads with worker processes (None:
            TorchRL's default, its cores minus the workers).
    """
    common = {
        "frames_per_batch": frames_per_batch,
        "total_frames": total_frames,
        "init_random_frames": init_random_frames,
        "device": device,
    }
    if options.in_process:
        return Collector(env, explore, auto_register_policy_transforms=False, **common)
    ray_class = _require_ray() if options.backend == "ray" else None
    steps = env.base_env.steps_taken  # a resumed run's (checkpointing.resume sets it)
    factories = [dataclasses.replace(env_factory, steps_taken=steps)] * options.workers
    if ray_class is not None:
        collector = _ray_collector(ray_class, options, factories, policy_factory, common)
    else:
        kind = MultiSyncCollector if options.sync else MultiAsyncCollector
        collector = kind(
            factories,
            policy=explore,  # the weights' source only: workers build theirs with the factory
            policy_factory=policy_factory,
            weight_sync_schemes={"policy": MultiProcessWeightSyncScheme()},
            auto_register_policy_transforms=False,
            num_threads=num_threads,
            num_sub_threads=1,
            **common,
        )
    collector.set_seed(worker_seed(seed, iteration))
    update_weights(collector, explore)
    return collector


def _require_ray() -> type:
    """TorchRL's ``RayCollector``; ``ImportError`` saying what to install when Ray is missing."""
    try:
        from torchrl.collectors.distributed import RayCollector
    except ImportError as err:  # pragma: no cover - torchrl ships it
        raise ImportError("collector.backend=ray needs torchrl.collectors.distributed") from err
    if importlib.util.find_spec("ray") is None:
        raise ImportError(
            'collector.backend=ray needs ray: pip install -e ".[distributed]"'
        ) from None
    return RayCollector


def _ray_collector(
    ray_class: type,
    options: CollectorOptions,
    factories: list,
    policy_factory: PolicyFactory,
    common: Mapping,
) -> BaseCollector:
    with warnings.catch_warnings():
        # "The policy is not an nn.Module ... update_policy_weights_ will be a no-op": said of
        # the absent central policy; the weights go out explicitly (update_weights)
        warnings.filterwarnings("ignore", message="The policy is not an nn.Module")
        return ray_class(
            factories,
            policy_factory=policy_factory,
            collector_class=Collector,
            collector_kwargs={"auto_register_policy_transforms": False},
            sync=options.sync,
            ray_init_config={"address": options.ray.address},
            remote_configs=options.ray.remote_config(),
            **common,
        )


def update_weights(collector: BaseCollector, explore: TensorDictSequential) -> None:
    """Sends the trainer's current weights (actors and noise) to the collector's workers,
    through TorchRL's weight-sync scheme of that collector (a no-op copy in process)."""
    if isinstance(collector, (Collector, MultiSyncCollector, MultiAsyncCollector)):
        collector.update_policy_weights_()  # the scheme reads them from ``explore``
    else:  # a RayCollector built from the factory: it holds no policy to read them from
        collector.update_policy_weights_(TensorDict.from_module(explore).data)

# DDPG for distributed, scalable leader-follower formations (Huang et al., Aerospace 2023).
# Every hyper-parameter of recipes/ddpg_formation.py lives here; the typed schema is
# formation/training/schema.py (a mistyped key or a wrong type fails at start).
defaults:
  - recipe_schema
  - _self_

seed: 0                      # seeds torch (networks, noise, sampling) and the env's own generator
device: cpu                  # torch device for env, networks and buffers
threads: 0                   # torch intra-op threads (0: torch's default)
output_dir: null             # run folder; null: outputs/<date>_<time>_<exp_name>

env:
  formation: paper-3         # training formation: a preset name or a YAML/JSON formation file
  num_envs: 64               # formations simulated in parallel
  config:                    # formation.EnvConfig by group (formation/config.py); others at their defaults
    world: {}                # e.g. +env.config.world.max_steps=300
    obstacles: {}            # e.g. +env.config.obstacles.max_obstacles=0
    vehicles:
      leader_turn_speed_fraction: 1.0  # the leader's turn range keeps its farthest slot below this share of follower_max_speed (0: its full turn rate)
    sensing:
      slot_error_scale: 2.0            # followers also see tanh(slot error in their body frame / this), m (0: off)
      leader_sees_half_width: true     # the leader sees its formation's half-width / sensing_range
      leader_sees_turn_range: true     # the leader sees its turn range / leader_max_turn_rate
      leader_sees_turn_rate: true      # the leader sees its current turn rate / its turn range
      follower_sees_turn_rate: true    # followers see their current turn rate / follower_max_turn_rate
    rewards:
      leader_clearance_weight: 0.5     # weight of the leader's penalty for coming within half-width + margin of an obstacle
      leader_turn_change_weight: 0.5   # weight of the leader's penalty on changing its turn rate between steps
      leader_turn_change_free_distance: 30.0  # that penalty fades out over this distance towards its clearance, m (0: everywhere)
      follower_turn_change_weight: 0.5 # weight of the followers' penalty on changing their turn rate between steps
      in_slot_bonus: 0.5               # reward per step of a follower within in_slot_radius of its slot
    randomization:                     # training episodes only (never in validation or evaluation)
      formation_scale_min: 0.6         # each episode scales the slot distances by a factor drawn from [min, max]
      formation_scale_max: 2.5         # (the upper end of that factor)
      bearing_jitter: 0.3              # each episode moves each slot bearing by up to this, rad
      start_jitter: 0.5                # each follower starts up to this times its slot distance off its start, m per m
      leader_width_scale_max: 3.0      # the leader trains with its half-width and radius widened by a factor drawn from [1, this]
      follower_only_obstacles: 8       # extra discs per layout that only the followers sense (contact: the collision penalty, ends nothing)
      training_position_noise: 0.5     # m: Gaussian error on every position the observations are computed from (the physics stays exact)
      training_heading_noise: 0.05     # rad: the same on every heading
      training_noise_fade_start: 5000  # env steps at full noise (half the run: collector.total_frames / env.num_envs = 10,000)
      training_noise_fade_end: 8000    # env steps from which it is off, falling linearly before (80 % of the run)

collector:
  frames_per_batch: 640      # env steps per iteration, all formations together
  total_frames: 640000       # env steps of training: the run's length (same seed, same run on any machine)
  init_random_frames: 6400   # first env steps taken with uniform random actions
  workers: 1                 # env processes (1: the training process steps the env itself); each steps env.num_envs / workers formations
  sync: true                 # with workers > 1: true waits for every worker each iteration (same seed, same run); false learns while they collect
  backend: local             # local (this machine's processes) | ray (a Ray cluster: pip install -e ".[distributed]")
  ray:                       # backend=ray only
    address: null            # ray.init address: null: the cluster `ray start` runs on this machine, else a new local one; auto; ray://host:10001
    num_cpus: 1              # CPUs each worker reserves
    num_gpus: 0              # GPUs each worker reserves
    memory_mb: 0             # memory each worker reserves, MiB (0: none)

buffer:
  memory_size: 100000        # transitions kept per group [paper]
  batch_size: 256            # transitions per gradient step [paper]

optim:
  actor_lr: 0.001            # Adam learning rate of the actors [paper]
  critic_lr: 0.002           # Adam learning rate of the critics [paper]
  updates_per_batch: 16      # gradient steps per group per iteration
  max_grad_norm: 1.0         # each gradient step clips the actor's and the critic's gradient to this norm (0: off)

loss:
  gamma: 0.95                # discount per step of the TD(0) target [paper]
  tau: 0.005                 # soft target update: target += tau * (network - target) per gradient step [paper]
  preactivation_weight:      # per group: actor loss + this * mean(pre-tanh action^2), keeps the action off the tanh's flat ends
    leader: 0.001
    followers: 0.001
  teacher_weight: 8.0        # followers: actor loss + this * mean((action - classical follower's action)^2) (0: off)

network:
  num_cells: 256             # hidden units per layer, actors and critics
  depth: 2                   # hidden layers
  activation: relu           # tanh | relu | elu

exploration:
  sigma_init: 0.5            # Gaussian action noise at the start (actions in [-1, 1])
  sigma_end: 0.05            # noise after annealing
  annealing_fraction: 0.95   # share of the iterations over which sigma falls linearly

train:
  time_budget_s: 0.0         # optional wall-clock limit of the whole run, the report included: training stops early enough for it, s (0: none; the run ends at total_frames)

eval:
  interval_frames: 64000     # validate the deterministic policy every this many env steps (0: never)
  num_layouts_during_training: 50   # validation layouts (disjoint from the bank) per formation of each validation
  selection_error_weight: 0.1   # validation score = success rate - this * settled slot error / d
  selection_formations: [recipes/formations/train-7.yaml]   # also validated (never evaluated): <run>/best.pt has the best score averaged over these and env.formation
  average_fraction: 0.6      # the deployed policy: the mean actor weights of the snapshots in this last share of total_frames (before it: the latest; 0: the current weights)
  snapshot_interval_frames: 16000  # a snapshot of the actor weights for that mean every this many env steps
  formations: [paper-3, paper-5, paper-9, recursive-27]   # final report, zero-shot beyond paper-3
  num_layouts: 100           # evaluation bank layouts per formation in the final report
  compare_classical: true    # add the classical controller's rows to the report
  render: true               # a trajectory plot and an animation per formation
  suites: []                 # robustness suites the report adds (formation/evaluation/suites.py), e.g. [dense, failures]

shield:                      # a safety filter of the actions at evaluation: never in training (formation/control/shield.py)
  report_rows: true          # the report adds "ddpg + shield" and "classical + shield" rows
  horizon_steps: 3           # a vehicle keeps its action unless holding it this many steps comes within margin of a contact ...
  leader_turn_angle: 0.6     # ... the leader's horizon: long enough to turn this far at its turn range, rad
  margin: 3.0                # clearance kept beyond contact, m
  turn_candidates: 9         # turn actions over [-1, 1] tried (each with the policy's acceleration and braking)

logger:
  backend: csv               # csv | wandb | none
  project: formation         # wandb project
  exp_name: ddpg_formation   # run name
  wandb_mode: offline        # offline | online | disabled (offline never needs a network)
  progress_bar: true         # tqdm bar with live return and success rate

checkpoint:
  interval_frames: 96000     # write <run>/checkpoint.pt every this many env steps (0: only at the end)
  resume: null               # path of a checkpoint to continue from

hydra:
  run:
    dir: outputs/hydra/${now:%Y-%m-%d_%H-%M-%S}
  output_subdir: null
  job:
    chdir: false

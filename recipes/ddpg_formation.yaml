# DDPG for distributed, scalable leader-follower formations (Huang et al., Aerospace 2023).
# Every hyper-parameter of recipes/ddpg_formation.py lives here; the typed schema is
# formation/recipe_config.py (a mistyped key or a wrong type fails at start).
defaults:
  - recipe_schema
  - _self_

seed: 0                      # seeds torch (networks, noise, sampling) and the env's own generator
device: cpu                  # torch device for env, networks and buffers
threads: 0                   # torch intra-op threads (0: torch's default)
output_dir: null             # run folder; null: outputs/<date>_<time>_<exp_name>

env:
  formation: paper-3         # training formation: a preset name or a YAML/JSON formation file
  mix_formations: []        # more training formations with as many followers (e.g. recipes/formations/chain-3.yaml) ...
  mix_share: 0.5             # ... drawn by this share of the episodes (the rest: env.formation)
  num_envs: 64               # formations simulated in parallel
  overrides:                 # formation.EnvConfig fields; add others with +env.overrides.max_steps=300
    slot_error_scale: 2.0    # followers also see tanh(slot error / 2 m): +19 pts paper-3, +42 pts paper-9 (docs/training.md)
    formation_scale_min: 0.6 # each training episode scales the slot distances by U(0.6, 2.5) ...
    formation_scale_max: 2.5
    bearing_jitter: 0.3      # ... and moves each slot bearing by U(-0.3, 0.3) rad
    leader_sees_half_width: true  # the leader sees its formation's half-width ...
    leader_clearance_weight: 0.5  # ... and is paid to keep that much room from obstacles
    leader_turn_speed_fraction: 1.0  # the leader's turn range shrinks with its formation's radius R: (20 - 10 m/s) / R ...
    leader_sees_turn_range: true     # ... and it sees that range (docs/training.md: paper-9 89 -> 91 %, seed 1 64 -> 87 %)
    leader_turn_change_weight: 0.5   # the leader pays for changing its turn rate from one step to the next ...
    leader_turn_change_free_distance: 30.0  # ... in open space only (faded out within 30 m of its clearance) ...
    leader_sees_turn_rate: true      # ... and sees its turn rate: no zig-zag, paper-3 settled error 8.2 -> 4.4 % over 8 seeds (docs/training.md)
    follower_only_obstacles: 8       # 8 training discs only the followers sense (contact: -100, ends nothing): paper-9 86 -> 93 %, recursive-27 34 -> 49 % over 6 seeds; settled error 4.7 -> 6.8 % (docs/training.md)
    in_slot_bonus: 0.5               # followers are paid 0.5 (SPEC: 0.1) per step within 1 m of their slot ...
    start_jitter: 0.5                # ... each follower starts up to 0.5 d off its start, behind its slot as well as ahead ...
    follower_turn_change_weight: 0.5 # ... pays for changing its turn rate ...
    follower_sees_turn_rate: true    # ... and sees it: settled error 6.8 -> 5.1 %, paper-9 93 -> 96 %, recursive-27 49 -> 55 % over 6 seeds (docs/training.md)
    leader_width_scale_max: 3.0      # the leader trains with its half-width and radius widened by U(1, 3): recursive-27 55 -> 66 % over 6 seeds (docs/training.md)

collector:
  frames_per_batch: 640      # env steps per iteration, all formations together
  total_frames: 1088000      # env steps of training (about 11 min at 1,600 frames/s on 2 cores)
  init_random_frames: 6400   # first env steps taken with uniform random actions

buffer:
  memory_size: 100000        # transitions kept per group [paper]
  batch_size: 256            # transitions per gradient step [paper]

optim:
  actor_lr: 0.001            # [paper]
  critic_lr: 0.002           # [paper]
  updates_per_batch: 16      # gradient steps per group per iteration
  leader_updates_per_batch: null  # the leader's own count (null: updates_per_batch)
  actor_update_interval: 1   # each group's actor steps at every this-th of its critic's gradient steps (TD3's delay: 2)
  max_grad_norm: 1.0         # gradient clipping (0: off)
  weight_decay: 0.0          # Adam weight decay
  fused: true                # Adam's fused kernel and a foreach gradient norm: the same update in fewer ops (false: one op per tensor)

loss:
  gamma: 0.95                # discount, TD(0) [paper]
  tau: 0.005                 # soft target update [paper]
  preactivation_weight:      # per group: actor loss + this * mean(pre-tanh action^2) (docs/training.md)
    leader: 0.001            # keeps the leader's turn off the tanh's flat end (seed 2 trains)
    followers: 0.001         # the followers' actor
  teacher_weight: 8.0        # followers: actor loss + this * mean((action - classical follower's action)^2): recursive-27 64.8 -> 68.8 %, its settled error 14.5 -> 7.8 % over 4 seeds (0: off; docs/training.md)

network:
  num_cells: 256             # hidden units per layer, actors and critics
  depth: 2                   # hidden layers
  activation: relu           # tanh | relu | elu
  critic_layer_norm: false   # a LayerNorm after each hidden layer of both critics (the actors never)

exploration:
  sigma_init: 0.5            # Gaussian action noise at the start (actions in [-1, 1])
  sigma_end: 0.05            # noise after annealing
  annealing_fraction: 0.6    # share of the iterations over which sigma falls linearly
  teacher_share_init: 0.0    # share of follower steps that execute the teacher's action (needs loss.teacher_weight > 0; 0: off) ...
  teacher_share_fraction: 0.2  # ... falling linearly to 0 over this share of the iterations

train:
  time_budget_s: 870.0       # wall-clock seconds of the whole run (0: no limit): keeps the default run under 15 min on a slow machine too ...
  budget_includes_report: true  # ... the report included: training stops early enough for it, by the classical rows' time measured first (false: the budget bounds training alone)

eval:
  interval_frames: 64000     # validate the deterministic policy every this many env steps (0: never)
  num_layouts_during_training: 50   # validation layouts (disjoint from the bank) for those checks
  use_best: false            # report best.pt (best validation score) instead of the last (averaged) weights
  selection_error_weight: 0.1   # validation score = success - this * settled slot error / d
  selection_formations: [recipes/formations/train-7.yaml]   # also validated (never evaluated): best.pt by the mean score
  keep_validated: false      # also keep each validated policy as <run>/validated/<frames>.pt
  average_fraction: 0.77     # policy = mean actor weights of the snapshots in the last 77 % of total_frames, from 256,000 (before: the latest; 0: current; docs/training.md)
  snapshot_interval_frames: 16000  # the average's snapshots every this many env steps, validated or not: runs stopped at 288,000 frames, recursive-27 55 -> 63 % over 4 seeds (null: at validations; docs/training.md)
  formations: [paper-3, paper-5, paper-9, recursive-27]   # final report, zero-shot beyond paper-3
  num_layouts: 100           # bank layouts of the final evaluation (SPEC §2)
  compare_classical: true    # add the classical controller's rows to the report
  render: true               # a trajectory plot and an animation per formation

shield:                      # a safety filter of the actions at evaluation: never in training (formation/shield.py)
  report_rows: true          # the report adds "ddpg + shield" and "classical + shield" rows: README run recursive-27 86 -> 97 % (docs/evaluation.md)
  horizon_steps: 3           # a vehicle keeps its action unless holding it this many steps comes within margin of a contact ...
  leader_turn_angle: 0.6     # ... the leader's horizon: long enough to turn this far at its turn range, rad
  margin: 1.0                # clearance kept beyond contact, m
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

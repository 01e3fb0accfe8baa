# A 3-vehicle chain, NOT in the evaluation set: f1 follows the leader, f2 follows f1, so half
# the followers' training experience is following a follower (as the level-2 and level-3
# followers of recursive-27 do). Train on it with env.formation=recipes/formations/chain-3.yaml.
followers:
  - {name: f1, parent: leader, distance: 20, type: left}
  - {name: f2, parent: f1, distance: 20, type: right}

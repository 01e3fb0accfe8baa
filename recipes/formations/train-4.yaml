# paper-3 plus one level-2 follower, NOT in the evaluation set: f3 follows f1 (Right of it at
# 20 m), so a third of the followers' training experience is following a follower, at 3/2 of
# paper-3's follower update cost. Train on it with env.formation=recipes/formations/train-4.yaml.
followers:
  - {name: f1, parent: leader, distance: 20, type: left}
  - {name: f2, parent: leader, distance: 20, type: right}
  - {name: f3, parent: f1, distance: 20, type: right}

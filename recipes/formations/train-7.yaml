# A 7-vehicle, 2-level training formation that is NOT in the evaluation set (paper-3/5/9,
# recursive-27 use +-3pi/4 at 20/40 m): other distances and bearings, a level-1 leader on each
# side, so followers meet neighbours and a moving parent-of-parent. The recipe validates on it
# (eval.selection_formations) to choose best.pt.
followers:
  - {name: f1, parent: leader, distance: 16, bearing: 2.6}
  - {name: f2, parent: leader, distance: 16, bearing: -2.6}
  - {name: l1, parent: leader, distance: 32, bearing: 2.6}
  - {name: l2, parent: leader, distance: 32, bearing: -2.6}
  - {name: f3, parent: l1, distance: 16, bearing: -2.6}
  - {name: f4, parent: l2, distance: 16, bearing: 2.6}

# The paper's experiments with the classical dispatchers (Table I and the graph-evolution ablation):
#   lmmcodrive experiment experiments/paper.yaml          (Town10HD found through $LMMCODRIVE_MAPS)
# paper-lmm.yaml adds the LMM rows and groupings for a configured endpoint.
name: paper
description: Town10HD, 10 CAVs, episodes 1-4; FCFS, DF, Hungarian; grouping manhattan vs all vs none; ADMM.
base:
  map: {name: Town10HD}
  fleet: {vehicles: 10}
  planner: {name: admm}
grid:
  groupings: [manhattan, all, none]
  methods: [fcfs, df, hungarian]
  episodes: 1-4

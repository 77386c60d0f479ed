# paper.yaml with the LMM: its scheduling rows beside the baselines, and its groupings in the ablation.
#   lmmcodrive experiment experiments/paper-lmm.yaml --lmm-base-url http://localhost:8000/v1 --lmm-model NAME
# (or $OPENAI_BASE_URL, or lmm.base_url below; OPENAI_API_KEY for OpenAI itself)
# Check the endpoint first with `lmmcodrive lmm check`; --dry-run prints how many calls the grid may make.
name: paper-lmm
description: Town10HD, 10 CAVs, episodes 1-4; FCFS, DF, Hungarian, LMM; grouping manhattan, all, none, lmm.
base:
  map: {name: Town10HD}
  fleet: {vehicles: 10}
  planner: {name: admm}
  lmm: {model: gpt-4o, group_every: 5}
grid:
  groupings: [manhattan, all, none, lmm+manhattan]
  methods: [fcfs, df, hungarian, lmm]
  episodes: 1-4

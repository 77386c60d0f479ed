# Fleet size from 10 to 100 CAVs on Town04 and Town10HD, with demand scaled with the fleet (request points,
# the first wave and the later waves in proportion to the paper's 10-CAV scenario), so that large fleets are busy.
#   lmmcodrive experiment experiments/scaling.yaml       (both maps found through $LMMCODRIVE_MAPS)
name: scaling
description: 10-100 CAVs on Town04 and Town10HD, demand in proportion; DF and Hungarian; ADMM with Manhattan groups.
base:
  planner: {name: admm, grouping: manhattan}
grid:
  maps: [Town04, Town10HD]
  fleet:
    - {vehicles: 10, demand.request_points: 40, demand.initial_requests: 10, demand.wave_max: 5}
    - {vehicles: 25, demand.request_points: 100, demand.initial_requests: 25, demand.wave_max: 12}
    - {vehicles: 50, demand.request_points: 200, demand.initial_requests: 50, demand.wave_max: 25}
    - {vehicles: 100, demand.request_points: 400, demand.initial_requests: 100, demand.wave_max: 50}
  methods: [df, hungarian]
  episodes: 1-2

# Fleet size from 10 to 100 CAVs on Town04 and Town10HD, with demand scaled with the fleet (request points, the
# first wave and the later waves in proportion to the paper's 10-CAV scenario), so that large fleets are busy.
# Town10HD holds only ~53 request points 15 m apart and ~34 cars 20 m apart, so the separations of request points
# and of the cars' spawn positions shrink as their numbers grow (as benchmarks/planning.py does for its fleets).
#   lmmcodrive experiment experiments/scaling.yaml       (both maps found through $LMMCODRIVE_MAPS)
name: scaling
description: 10-100 CAVs on Town04 and Town10HD, demand in proportion; DF and Hungarian; ADMM with Manhattan groups.
base:
  planner: {name: admm, grouping: manhattan}
  render: {record: false}
grid:
  maps: [Town04, Town10HD]
  fleet:
    - {vehicles: 10, demand.request_points: 40, demand.initial_requests: 10, demand.wave_max: 5}
    - {vehicles: 25, fleet.spawn_separation: 12.0, demand.request_points: 100, demand.point_separation: 6.0, demand.initial_requests: 25,
       demand.wave_max: 12}
    - {vehicles: 50, fleet.spawn_separation: 8.0, demand.request_points: 200, demand.point_separation: 3.0, demand.initial_requests: 50,
       demand.wave_max: 25}
    - {vehicles: 100, fleet.spawn_separation: 6.0, demand.request_points: 400, demand.point_separation: 1.5, demand.initial_requests: 100,
       demand.wave_max: 50}
  methods: [df, hungarian]
  episodes: 1-2

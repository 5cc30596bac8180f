# The harder suite (issue 23): 60 m x 40 m surveys over 2-3 m of relief in 150-300 trees per hectare,
# flown at 2, 4 and 6 m/s by tangent bug and Bug2 side by side.
#   sylvan suite run examples/suites/harder.yaml --out out/harder [--workers 2 | --ray auto]
name: harder-30
worlds:
  - seeds: 0-29
recipe: harder
navigators: [tangent_bug, bug2]
speeds_mps: [2, 4, 6]
survey_xy_m: [[-2, -20], [58, -20], [58, 20], [-2, 20]]
max_mission_s: 600

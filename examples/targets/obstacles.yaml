# Three targets in a gel phantom (r = 150 mm) with inclusions the track must keep 1.5 mm away from:
# a vessel-like disc across the empty-tissue optimum's first arc (alone it moves the port from
# x = 10.2 to 23.3 mm: 190.1 -> 207.2 mm of damage) and a non-convex polygon across that detour,
# which sends the optimum to the other side (port x = 167.5 mm, order P1-P3-P2, 254.7 mm).
radius_mm: 150.0
targets_mm: [[60.0, 40.0], [95.0, 70.0], [130.0, 55.0]]
entry_range_mm: [-50.0, 200.0]
clearance_mm: 1.5
obstacles:
  - circle: [80.0, 50.0, 5.0]
  - polygon: [[40.0, 24.0], [50.0, 22.0], [52.0, 32.0], [46.0, 28.0], [38.0, 33.0]]

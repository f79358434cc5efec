# Three targets in a 10 cm gel phantom, r = 150 mm.
radius_mm: 150.0
targets_mm: [[60.0, 40.0], [95.0, 70.0], [130.0, 55.0]]

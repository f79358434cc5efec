# Five targets (brachytherapy-like seed row), r = 150 mm, ports between 0 and 200 mm.
radius_mm: 150.0
targets_mm: [[70.0, 50.0], [85.0, 75.0], [100.0, 40.0], [115.0, 80.0], [130.0, 60.0]]
entry_range_mm: [0.0, 200.0]

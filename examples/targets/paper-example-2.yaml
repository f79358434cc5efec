# The paper's Table I, Example 2 (two targets, r = 124.8 mm), on the entry range that reproduces it.
radius_mm: 124.8
targets_mm: [[102.4, 61.0], [128.8, 68.7]]
entry_range_mm: [50.0, 150.0]

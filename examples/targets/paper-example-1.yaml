# The paper's Table I, Example 1 (two targets, r = 157 mm).
radius_mm: 157.0
targets_mm: [[89.1, 68.2], [102.4, 64.0]]

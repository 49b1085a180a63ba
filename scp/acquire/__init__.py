"""Acquisition: sweep plans and their monotonic passes (plan), the settling detector
(settle), trial outlier rejection (outliers), and the journaled sweep runner (sweep)."""

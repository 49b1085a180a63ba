schema: scp.plan/1
name: lhs
description: >
  A space-filling identification plan for the non-affine bases (scp identify --basis auto):
  1024 Latin-hypercube pressure vectors over the whole 0-500 kPa box, rounded to 5 kPa, so
  the model sees every pressure range, including the band just above the muscles' threshold
  where a grid of a few levels sees nothing. 3 repeats for outlier rejection; the transients
  of one repeat feed the transfer functions. About 6.5 hours of rig time; about 165 s of CPU on
  the simulator (README, 'What to expect').
seed: 0
design:
  kind: lhs
  n: 1024
  round_kpa: 5
repeats: 3
transients:
  repeats: 1

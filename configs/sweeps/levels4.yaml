schema: scp.plan/1
name: levels4
description: >
  An identification plan for the non-affine bases: every regulator at 0, 167, 333 and
  500 kPa in the regular one-quarter fraction of the 4^6 grid (1024 configurations,
  defining relation: level indices sum to 0 mod 4), so each input's cubic effect is
  estimable (three levels, as in demo.yaml, identify at most a quadratic). 3 repeats for
  outlier rejection; the transients of one repeat feed the transfer functions. About
  5.5 hours of rig time; well under a minute on the simulator.
seed: 0
design:
  kind: factorial
  levels: [0, 167, 333, 500]
  fraction: true
repeats: 3
transients:
  repeats: 1

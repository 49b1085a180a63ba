schema: scp.plan/1
name: demo
description: >
  The default demo plan. Every regulator at 0, 250 and 500 kPa in the regular one-third
  fraction of the 3^6 grid (243 configurations, defining relation: level indices sum to
  0 mod 3, resolution VI, so every input's linear and quadratic effects and every
  two-input interaction are estimable), 3 repeats each so outlier rejection has a
  majority to work with, and the transients of every step for the transfer functions.
  About 1.6 hours of rig time; about 48 s of CPU on the simulator (README, 'What to expect'). For the full grid,
  drop `fraction` (729 configurations); for the paper's scale use full4.yaml.
seed: 0
design:
  kind: factorial
  levels: [0, 250, 500]
  fraction: true
repeats: 3

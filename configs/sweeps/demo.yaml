schema: scp.plan/1
name: demo
description: >
  The default demo plan: a 3-level full factorial of all six regulators over 0-500 kPa
  (729 configurations, every input at 0, 250 and 500 kPa against every combination of the
  others), 3 repeats each, so outlier rejection has a majority to work with.
seed: 0
design:
  kind: factorial
  levels: [0, 250, 500]
repeats: 3

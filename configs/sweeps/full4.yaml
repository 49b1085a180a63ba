schema: scp.plan/1
name: full4
description: >
  The paper's scale: a 4-level full factorial of all six regulators over 0-500 kPa
  (4096 configurations), 20 repeats each (81920 trials), in monotonic passes.
seed: 0
design:
  kind: factorial
  levels: [0, 166.667, 333.333, 500]
repeats: 20
transients:
  repeats: 1          # transients of the first repeat are plenty for the transfer functions

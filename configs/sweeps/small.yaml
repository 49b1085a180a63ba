schema: scp.plan/1
name: small
description: >
  A tiny plan for tests: a 2-level factorial of the first segment plus three explicit
  vectors, 3 repeats, slightly shorter timeouts than the defaults.
seed: 0
design:
  - kind: factorial
    groups:
      - {actuators: [p1, p2, p3], levels: [0, 300]}
  - kind: list
    configs:
      - [100, 0, 0, 150, 0, 0]
      - [200, 0, 0, 300, 0, 150]
      - [0, 0, 0, 0, 250, 250]
repeats: 3
settle:
  timeout_s: 12.0
  vent_timeout_s: 8.0

# Targets for the demo model (tip displacement from the calibrated zero pose, mm).
schema: scp.targets/1
unit: mm
targets:
  - {name: ahead, x: 120, y: -30, z: 55}
  - {name: left, x: -60, y: 90, z: 55}
  - {name: right, x: -60, y: -90, z: 55}

# The default rig: scp's built-in simulated two-segment pneumatic manipulator.
# Every parameter below is optional (these are the defaults in scp/rig/sim.py and
# scp/rig/physics.py); figures come from the paper's hardware (Sokolov et al., Actuators 2025,
# 14(7):352, section 2.1) and the literature cited beside them (DESIGN.md sections 1 and 5).
schema: scp.rig/1
name: sim-default
kind: sim
actuators:
  names: [p1, p2, p3, p4, p5, p6]   # p1-p3 segment 1 (base), p4-p6 segment 2 (tip)
  segments: [[p1, p2, p3], [p4, p5, p6]]   # base first (the pcc model kind reads them)
  min_kpa: 0
  max_kpa: 500                      # the method's cap, protects the muscles (paper 2.1)
  hardware_max_kpa: 600             # FESTO VEAB regulators: 0-600 kPa full scale
sensors: [tip1, tip2]               # one tracker sensor per segment tip; tip2 is the arm's tip
sim:
  seed: 0                           # `scp ... --seed N` overrides; same seed, same samples
  arm:
    segment_length_mm: 400          # DMSP-10-400N nominal length, two segments
    muscle_radius_mm: 25            # muscle axis to backbone axis
    muscle_angles_deg: [0, 120, 240]  # three muscles 120 deg apart (p1/p4 at 0 deg)
    segment2_twist_deg: 60          # segment 2's muscles sit between segment 1's
    muscle_rest_length_mm: 400      # a vented muscle on the unbent arm has zero contraction
    bending_stiffness_nmm2: 2.5e6   # backbone EI: one muscle at 500 kPa bends a segment ~34 deg
    axial_stiffness_n_per_mm: 20    # backbone: all three muscles at 500 kPa shorten it ~6 %
    plate_mass_kg: [0.25, 0.25]     # tip plates + sensor + fittings, segment 1 and 2
    gravity_m_s2: 9.81
    mounting: hanging               # hanging from the base (tracker z up) | upright
    base_mm: [120, 0, 950]          # base position in the tracker (source) frame
  muscle:                           # FESTO DMSP-10 force map, Martens & Boblan 2017,
    threshold_kpa: 55               # Actuators 6(4):33: no force below about 50-65 kPa
    passive_stretch_n_per_mm: 10    # braided sleeve stretched beyond nominal length
    table:
      pressures_kpa: [260, 360, 441, 529, 650]
      contraction_pct: [0, 6.4, 12.4, 18.4, 20.8]
      force_n:                      # one row per pressure, one column per contraction
        - [196, 0, 0, 0, 0]
        - [284, 71, 0, 0, 0]
        - [359, 132, 46, 0, 0]
        - [434, 194, 92, 0, 0]
        - [542, 283, 159, 46, 0]
      free_contraction_pct: [5, 10, 16, 18, 20.8]   # force reaches zero (slack beyond)
  regulator:
    dead_time_s: 0.044              # command to first pressure change (DESIGN.md 5)
    tau_inflate_s: 0.05             # first-order lag inflating (VEAB < 20 ms + line volume)
    tau_deflate_s: 0.12             # deflating is slower (exhaust through the regulator)
  structure:
    tau_fast_s: 0.185               # structural settling + viscoelastic creep (0.5-1 s):
    tau_creep_s: 0.7                #   a step settles in 0.70 s (5 % band) / 0.92 s (2 %),
    creep_fraction: 0.03            #   median; DMSP-10 step settling median is 0.67-1.0 s
    hysteresis_width_kpa: 25        # play operator: unloading lags loading by ~7 % of stroke
    equilibrium_tol_kpa: 0.5        # simulator accuracy: re-solve the equilibrium every 0.5 kPa
  tracker:                          # Polhemus Viper class electromagnetic tracker
    rate_hz: 100                    # up to 960 Hz on the real device
    noise_mm: 0.2                   # white position noise, std per axis
    noise_deg: 0.05                 # white angular noise, std per angle
    distortion_mm: 0.6              # smooth static field distortion, |d| <= this (< 1 mm)
    distortion_wavelength_mm: 600
    distortion_seed: 7              # the distortion is a property of the room, not the run
    jump_axis_xy_mm: [0, 0]         # the field's symmetry axis (vertical line through the source)
    jump_zone_radius_mm: 40         # near it readings jump (paper section 4) ...
    jump_rate_hz: 0.5               # ... episodes start at this rate while inside the zone,
    jump_duration_s: 0.4            # last this long on average,
    jump_mm: 6                      # and offset the reading by about this much
    drift_mm_per_sqrt_s: 0.002      # slow zero drift (random walk)
    drift_deg_per_sqrt_s: 0.0005
    drift_rate_mm_per_s: 0          # linear drift (fault injection for tests)
    drift_rate_deg_per_s: 0
    silent: false                   # true: the tracker delivers nothing (fault injection)

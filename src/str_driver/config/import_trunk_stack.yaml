# `import` config for StanfordASL/trunk-stack's DC-motor logs (stack/main/data/trajectories/
# dynamic/dc_motor_archive/): observations_*.csv (ID, x1..z3 of three mocap disks, metres)
# with control_inputs_*.csv (ID, u1..u6: Talon SRX PercentOutput in [-1, 1]), one row per
# 100 Hz callback.
#
#   import observations_beta_controlled_200g.csv --inputs control_inputs_beta_controlled.csv \
#       --config share/str_driver/config/import_trunk_stack.yaml -o bags/ts_200g
ts: 0.01                  # one mocap frame and one input per callback
join: ID                  # observations have one row more than inputs: paired by ID
length_unit: m
tip:                      # disk 3 is the tip; their y points up the trunk (the tip hangs
  x: {column: x3}         # at y < 0), so our z (down the trunk axis) is -y3 and our
  y: {column: z3}         # (x, y, z) = (x3, z3, -y3) is right-handed
  z: {column: y3, scale: -1.0}
inputs:
  columns: [u1, u2, u3, u4, u5, u6]
  kind: level             # effort levels, not increments
  output: level
  # the authors' net bending vector (their input generator beta_sampling): motor i pulls
  # along angles_deg[i] with lever weight weights[i]; 1.4 tip (u1, u6), 1.0 middle
  # (u2, u5), 0.75 base (u3, u4). u1 = sum w cos(a) c, u2 = sum w sin(a) c.
  projection:
    angles_deg: [165.0, 45.0, 195.0, 105.0, -45.0, 255.0]
    weights: [1.4, 1.0, 0.75, 0.75, 1.0, 1.4]

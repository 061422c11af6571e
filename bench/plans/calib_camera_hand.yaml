# The hand-laid plate plan that fixtures/plans/calib_camera.yaml was until 2026-12-23 (issue 31 §3): kept so that
# bench/camera_cover.py can show what a plan made for another camera leaves uncovered. Not for use.
# Camera calibration: the circle plate on a stand 40 mm above the board, at eight tilts (about its own centre:
# level, +-28 deg about either plate axis, and four diagonal 20/20 deg tilts), each seen from four C-arm poses with
# the table moved about so that the plate sweeps the image. 32 views, tilts relative to the camera up to ~45 deg.
# Then: calibrate camera SESSION --out camera.yaml
name: calib_camera
lab: ../lab/default.yaml
object: ../targets/circle_plate.yaml
placements:
  - {T_board_from_obj: {translation_mm: [197.965, 76.187, -59.733], rotation_deg: [-0.686, -28.998, 90.733]}}  # tilt 0, 0
  - {T_board_from_obj: {translation_mm: [193.726, 87.055, -79.436], rotation_deg: [21.314, -28.998, 90.733]}}  # tilt 22, 0
  - {T_board_from_obj: {translation_mm: [193.467, 65.259, -40.121], rotation_deg: [-22.686, -28.998, 90.733]}}  # tilt -22, 0
  - {T_board_from_obj: {translation_mm: [197.840, 71.233, -44.490], rotation_deg: [-0.605, -7.000, 90.474]}}  # tilt 0, 22
  - {T_board_from_obj: {translation_mm: [198.022, 86.490, -72.010], rotation_deg: [-0.953, -50.996, 91.141]}}  # tilt 0, -22
  - {T_board_from_obj: {translation_mm: [195.699, 75.702, -64.957], rotation_deg: [15.384, -12.999, 90.539]}}  # tilt 16, 16
  - {T_board_from_obj: {translation_mm: [195.649, 71.512, -57.399], rotation_deg: [-16.848, -44.997, 91.000]}}  # tilt -16, -16
  - {T_board_from_obj: {translation_mm: [195.730, 94.902, -80.787], rotation_deg: [15.152, -44.997, 91.000]}}  # tilt 16, -16
grid:
  rx: {values: [-12, 12]}
  ry: {values: [-12, 12]}
  rz: {values: [0]}
  sid: {uniform: [1060, 1170]}
  fov: {values: [300]}
  tx: {uniform: [-50, 50]}
  ty: {uniform: [-40, 40]}
  tz: {values: [700]}
seed: 11
order: nearest

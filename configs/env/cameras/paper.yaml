# The paper's three cameras (front-left, front, front-right) at 768x432 (docs/design.md section 4).
# Frames: ego x forward, y left, z up from the ground; camera frame OpenCV (x right, y down, z forward).
# yaw_deg: about ego z, positive = looking left; pitch_deg: about ego y, positive = tilted down.
# Mounted on the roof centre, slightly forward of the vehicle centre (highway-env's position), 1.6 m high:
# just above the 1.5 m boxes, so that the tops of other vehicles show (as from an SUV roof).
vehicle_height: 1.5           # [m] height of the rendered vehicle boxes
near: 0.1                     # [m] nearest rendered / visible depth
marking_antialias: true       # thicken far lane markings to about one pixel instead of letting them alias away
cameras:
  - {name: front_left,  position: [0.5, 0.0, 1.6], yaw_deg: 55.0,  pitch_deg: 0.0, hfov_deg: 70.0, width: 768, height: 432}
  - {name: front,       position: [0.5, 0.0, 1.6], yaw_deg: 0.0,   pitch_deg: 0.0, hfov_deg: 70.0, width: 768, height: 432}
  - {name: front_right, position: [0.5, 0.0, 1.6], yaw_deg: -55.0, pitch_deg: 0.0, hfov_deg: 70.0, width: 768, height: 432}

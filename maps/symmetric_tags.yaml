# tagloc tag map: official AprilTag frames (x right, y down, z into the tag)
frame_id: map
family: tag36h11
default_size_m: 0.2
tags:
- id: 0
  size_m: 0.2
  position: [-5.0, -8.0, 0.8]
  orientation: [-0.707106781, -0.0, 0.0, 0.707106781]
- id: 1
  size_m: 0.2
  position: [1.0, -8.0, 0.8]
  orientation: [-0.707106781, -0.0, 0.0, 0.707106781]
- id: 2
  size_m: 0.2
  position: [6.0, -8.0, 0.8]
  orientation: [-0.707106781, -0.0, 0.0, 0.707106781]
- id: 3
  size_m: 0.2
  position: [8.0, -2.0, 0.8]
  orientation: [-0.5, -0.5, 0.5, 0.5]
- id: 4
  size_m: 0.2
  position: [4.0, 8.0, 0.8]
  orientation: [-0.0, -0.707106781, 0.707106781, 0.0]

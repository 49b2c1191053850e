# tagloc tag map: official AprilTag frames (x right, y down, z into the tag)
frame_id: map
family: tag36h11
default_size_m: 0.2
tags:
- id: 0
  size_m: 0.2
  position: [8.0, 1.0, 0.8]
  orientation: [-0.707106781, -0.0, 0.0, 0.707106781]
- id: 1
  size_m: 0.2
  position: [11.0, 1.0, 0.8]
  orientation: [-0.707106781, -0.0, 0.0, 0.707106781]
- id: 2
  size_m: 0.2
  position: [14.0, 1.0, 0.8]
  orientation: [-0.707106781, -0.0, 0.0, 0.707106781]
- id: 3
  size_m: 0.2
  position: [17.0, 1.0, 0.8]
  orientation: [-0.707106781, -0.0, 0.0, 0.707106781]
- id: 4
  size_m: 0.2
  position: [20.0, 1.0, 0.8]
  orientation: [-0.707106781, -0.0, 0.0, 0.707106781]
- id: 5
  size_m: 0.2
  position: [23.0, 1.0, 0.8]
  orientation: [-0.707106781, -0.0, 0.0, 0.707106781]
- id: 6
  size_m: 0.2
  position: [26.0, 1.0, 0.8]
  orientation: [-0.707106781, -0.0, 0.0, 0.707106781]
- id: 7
  size_m: 0.2
  position: [29.0, 1.0, 0.8]
  orientation: [-0.707106781, -0.0, 0.0, 0.707106781]
- id: 8
  size_m: 0.2
  position: [32.0, 1.0, 0.8]
  orientation: [-0.707106781, -0.0, 0.0, 0.707106781]
- id: 9
  size_m: 0.2
  position: [35.0, 1.0, 0.8]
  orientation: [-0.707106781, -0.0, 0.0, 0.707106781]
- id: 10
  size_m: 0.25
  position: [40.0, -0.45, 0.8]
  orientation: [-0.5, 0.5, -0.5, 0.5]
- id: 11
  size_m: 0.25
  position: [40.0, 0.45, 0.8]
  orientation: [-0.5, 0.5, -0.5, 0.5]

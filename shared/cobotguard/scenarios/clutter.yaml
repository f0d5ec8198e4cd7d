# Random static clutter (drawn once by hand, jittered per seed): boxes and cylinders of several heights
# around a three-waypoint goal path; no obstacle covers a waypoint.
name: clutter
duration: 8.0
mode: protective
tool: {size: [0.08, 0.14, 0.10], offset: [0.0, 0.0, 0.05]}
robot:
  q0: [-0.399073, -0.320159, -1.689232, 0.0, -1.132202, -0.399073]  # TCP at the first waypoint
goal_path:
  waypoints: [[0.35, -0.35, 0.35], [0.65, 0.0, 0.3], [0.45, 0.35, 0.3]]
  rpy: [3.141592653589793, 0.0, 3.141592653589793]
  speed: 0.2
obstacles:
  - {shape: box, size: [0.12, 0.12, 0.25], position: [0.55, -0.25, 0.125], yaw: 0.4}
  - {shape: cylinder, size: [0.05, 0.40], position: [0.72, -0.30, 0.20]}
  - {shape: box, size: [0.10, 0.20, 0.30], position: [0.40, 0.05, 0.15]}
  - {shape: cylinder, size: [0.07, 0.20], position: [0.72, 0.25, 0.10]}
  - {shape: box, size: [0.15, 0.08, 0.35], position: [0.25, 0.28, 0.175], yaw: -0.5}
success: {position_tol: 0.02}
randomize: {obstacle_position: 0.04, goal_position: 0.01}

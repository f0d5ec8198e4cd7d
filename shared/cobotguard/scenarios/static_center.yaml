# Section IV-D / Table II "static": a box fixed at the workspace centre; the EE goal moves from left
# (+y) to right (-y) through it at 0.25 m/s. Left/right seen from behind the robot looking along +x.
name: static_center
duration: 6.0
mode: protective
tool: {size: [0.08, 0.14, 0.10], offset: [0.0, 0.0, 0.05]}
robot:
  q0: [0.921267, -0.666367, -1.428796, 0.0, -1.04643, 0.921267]     # TCP at the first waypoint
goal_path:
  waypoints: [[0.5, 0.35, 0.25], [0.5, -0.35, 0.25]]
  rpy: [3.141592653589793, 0.0, 3.141592653589793]
  speed: 0.25
obstacles:
  - {shape: box, size: [0.10, 0.10, 0.30], position: [0.5, 0.0, 0.15], velocity: [0.0, 0.0, 0.0], yaw: 0.0}
success: {position_tol: 0.02}
randomize: {obstacle_position: 0.02, goal_position: 0.01}

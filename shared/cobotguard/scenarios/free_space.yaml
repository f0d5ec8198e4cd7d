# Goal path in free space, no obstacles: the 1 mm tracking-accuracy scenario.
# rpy [pi, 0, pi] is tool z down with joint5 near 0 (the home pose's yaw); DEFAULT_RPY's yaw 0 puts
# joint5 near +-pi, close to its +-215 deg limit along long paths.
name: free_space
duration: 8.0
mode: engage
tool: {size: [0.08, 0.14, 0.10], offset: [0.0, 0.0, 0.05]}
robot:
  q0: [-0.029807, -0.274061, -1.600547, 0.0, -1.266985, -0.029807]   # TCP at the first waypoint
goal_path:
  waypoints: [[0.45, -0.2, 0.4], [0.55, 0.15, 0.3]]
  rpy: [3.141592653589793, 0.0, 3.141592653589793]
  speed: 0.1
obstacles: []
success: {position_tol: 0.001}
randomize: {goal_position: 0.02}

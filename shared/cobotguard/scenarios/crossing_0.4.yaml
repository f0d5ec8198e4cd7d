# Table II dynamic case at 0.4 m/s (Fig. 7A): the EE goal moves right (-y) -> left (+y) at 0.25 m/s; an
# obstacle spawned on the left side of the workspace moves at 0.4 m/s toward the centre of the EE path
# (the two move in opposite directions). Left/right seen from behind the robot looking along +x.
name: crossing_0.4
duration: 6.0
mode: engage
tool: {size: [0.08, 0.14, 0.10], offset: [0.0, 0.0, 0.05]}
robot:
  q0: [-0.300185, -0.666367, -1.428796, 0.0, -1.04643, -0.300185]   # TCP at the first waypoint
goal_path:
  waypoints: [[0.5, -0.35, 0.25], [0.5, 0.35, 0.25]]
  rpy: [3.141592653589793, 0.0, 3.141592653589793]
  speed: 0.25
obstacles:
  - {shape: cylinder, size: [0.06, 0.35], position: [0.5, 0.5, 0.175], velocity: [0.0, -0.4, 0.0]}
success: {position_tol: 0.02}
randomize: {obstacle_position: 0.03, obstacle_speed: 0.1, goal_position: 0.01}

# free_space (shared/cobotguard/scenarios) cut to 2.5 s: a 7.5 cm goal path, for the tests that launch the live
# services only to check the launch and the report (tests/test_eval.py, tests/test_eval_ours.py).
name: free_space_short
duration: 2.5
mode: engage
tool: {size: [0.08, 0.14, 0.10], offset: [0.0, 0.0, 0.05]}
robot:
  q0: [-0.029807, -0.274061, -1.600547, 0.0, -1.266985, -0.029807]   # TCP at the first waypoint
goal_path:
  waypoints: [[0.45, -0.2, 0.4], [0.47, -0.13, 0.38]]
  rpy: [3.141592653589793, 0.0, 3.141592653589793]
  speed: 0.1
obstacles: []
success: {position_tol: 0.001}

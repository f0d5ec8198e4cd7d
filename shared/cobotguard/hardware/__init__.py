"""Real hardware in place of the sim: the Indy7 bridge over IndyDCP3 (``indy7``: the core; ``dcp``: the client;
``fake_indy7``: a protocol-level test double of the robot controller) and the RealSense depth bridge
(``realsense``: the core; ``depth_sources``: the camera through pyrealsense2 and frames from files; ``extrinsics``: the
camera pose file), and the camera's calibration (``calibration``: the solve; ``calibration_capture`` and
``calibration_samples``: taking and storing the images; ``calibration_synth``: synthetic scenes with a known
camera, for its tests and bench/calibration_noise.py). docs/real_robot.md."""

"""Real hardware in place of the sim: the Indy7 bridge over IndyDCP3 (``indy7``: the core; ``dcp``: the client;
``fake_indy7``: a protocol-level test double of the robot controller). docs/real_robot.md."""

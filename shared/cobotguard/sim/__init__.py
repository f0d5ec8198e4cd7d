"""The MuJoCo simulation core: ``world.SimWorld`` (robot, obstacles, ground-truth contacts),
``camera.DepthCamera`` (the fixed D435-like depth camera, ray cast with ``mj_multiRay``) and ``esdf``
(analytic signed distances to the scene). Pure: no Zenoh, no threads; ``services/sim`` is the shell."""

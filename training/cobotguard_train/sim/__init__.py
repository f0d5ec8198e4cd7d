"""Batched torch simulator for training data and RL (torch + numpy + the robot table only).

Layering (imports flow downwards): ``config`` -> ``kinematics`` -> ``scene`` -> ``camera`` / ``labels`` /
``costs`` -> ``env`` -> ``nominal``.
"""

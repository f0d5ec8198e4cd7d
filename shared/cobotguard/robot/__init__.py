"""The robot: one table (``table.py``) from which URDF, MJCF and every kinematics implementation derive."""

from cobotguard.robot.table import INDY7, RobotTable

__all__ = ["INDY7", "RobotTable"]

"""Shared jaxtyping aliases used across jaxslam signatures."""

from jaxtyping import Array, Bool, Float, Int, Key, PRNGKeyArray

Pose2 = Float[Array, "3"]
"""An SE(2) pose ``(x, y, theta)``; metres and radians, theta wrapped to [-pi, pi)."""
Point2 = Float[Array, "2"]
"""A 2D point ``(x, y)`` in metres."""
Scalar = Float[Array, ""]
PRNGKey = PRNGKeyArray | Key[Array, ""]

__all__ = ["Array", "Bool", "Float", "Int", "Key", "PRNGKey", "Point2", "Pose2", "Scalar"]
